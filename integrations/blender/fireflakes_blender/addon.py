"""Blender side of the add-on: preferences, the `fireflakes.generate` operator, the menu entry."""
import os
import sys
import time

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from . import runner, sequence

PACKAGE = __package__
INSTANCER = "fireflakes instancer"


# ---------------------------------------------------------------------------------------------
# Preferences
# ---------------------------------------------------------------------------------------------


class FIREFLAKES_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    binary_path: StringProperty(
        name="fireflakes binary",
        description="The fireflakes executable: a path, or a name looked up on PATH",
        subtype="FILE_PATH",
        default="fireflakes",
    )

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "binary_path")
        try:
            col.label(text=f"Found: {runner.resolve_binary(bpy.path.abspath(self.binary_path))}", icon="CHECKMARK")
        except runner.RunnerError as e:
            col.label(text=str(e), icon="ERROR")


def preferred_binary(context):
    """Preference > $FIREFLAKES_BINARY > `fireflakes` on PATH."""
    addon = context.preferences.addons.get(PACKAGE)
    if addon is not None and addon.preferences is not None:
        value = addon.preferences.binary_path.strip()
        if value and value != "fireflakes":
            return bpy.path.abspath(value)
    return os.environ.get("FIREFLAKES_BINARY", "").strip() or "fireflakes"


# ---------------------------------------------------------------------------------------------
# Import and instancer
# ---------------------------------------------------------------------------------------------


def import_flakes(path, set_frame_range):
    """Import the animated stage; returns the new POINTCLOUD object."""
    before = set(bpy.data.objects)
    res = bpy.ops.wm.usd_import(
        filepath=path,
        import_points=True,
        import_cameras=False,
        import_lights=False,
        import_materials=False,
        import_volumes=False,
        import_shapes=False,
        set_frame_range=set_frame_range,
        create_collection=False,
        relative_path=bool(bpy.data.filepath),
    )
    if "FINISHED" not in res:
        raise runner.RunnerError(f"{path}: Blender's USD importer returned {sorted(res)}")
    new = [o for o in bpy.data.objects if o not in before]
    clouds = [o for o in new if o.type == "POINTCLOUD"]
    if len(clouds) != 1:
        raise runner.RunnerError(
            f"{path}: expected one point cloud from the import, got "
            f"{', '.join(f'{o.name} ({o.type})' for o in new) or 'nothing'}"
        )
    return clouds[0]


def instancer_group():
    """A Geometry Nodes group: an ico sphere on every point, scaled by the point's `radius`.

    Point attributes (velocity, temperature, age, life, id) carry over to the instances; a shader
    reads them with an Attribute node of type Instancer."""
    group = bpy.data.node_groups.get(INSTANCER)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(INSTANCER, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    n = group.nodes
    gin = n.new("NodeGroupInput")
    gout = n.new("NodeGroupOutput")
    sphere = n.new("GeometryNodeMeshIcoSphere")
    sphere.inputs["Radius"].default_value = 1.0
    sphere.inputs["Subdivisions"].default_value = 1
    radius = n.new("GeometryNodeInputNamedAttribute")
    radius.data_type = "FLOAT"
    radius.inputs["Name"].default_value = "radius"
    inst = n.new("GeometryNodeInstanceOnPoints")
    gin.location, sphere.location, radius.location = (-400, 0), (-400, -150), (-400, -320)
    inst.location, gout.location = (-100, 0), (150, 0)
    link = group.links.new
    link(gin.outputs["Geometry"], inst.inputs["Points"])
    link(sphere.outputs["Mesh"], inst.inputs["Instance"])
    link(radius.outputs["Attribute"], inst.inputs["Scale"])
    link(inst.outputs["Instances"], gout.inputs["Geometry"])
    return group


def add_instancer(obj):
    mod = obj.modifiers.new("fireflakes instancer", "NODES")
    mod.node_group = instancer_group()
    return mod


# ---------------------------------------------------------------------------------------------
# The operator
# ---------------------------------------------------------------------------------------------


class FIREFLAKES_OT_generate(bpy.types.Operator):
    """Generate fire flakes from an OpenVDB fire sequence with the fireflakes tool and import them
    as an animated point cloud"""

    bl_idname = "fireflakes.generate"
    bl_label = "Fire flakes from VDB sequence"
    bl_options = {"REGISTER"}

    filepath: StringProperty(
        name="Fire cache",
        description="Any one .vdb of the fire sequence; the frame pattern and range come from the files beside it",
        subtype="FILE_PATH",
    )
    filter_glob: StringProperty(default="*.vdb", options={"HIDDEN"})
    output_dir: StringProperty(
        name="Output folder",
        description="Folder for flakes.usda (relative paths are relative to the .blend file)",
        subtype="DIR_PATH",
        default="//fireflakes",
    )
    method: EnumProperty(
        name="Method",
        items=[
            ("neural", "Neural", "The learned generator and velocity modifier (Choi et al. 2021)"),
            ("physics", "Physics", "The physically based births and motion (Kim et al. 2017)"),
        ],
        default="neural",
    )
    amount: FloatProperty(
        name="Amount",
        description="Neural: the artist's amount in [0, 1] (fraction of classified births kept)",
        min=0.0,
        max=1.0,
        default=1.0,
    )
    seed: IntProperty(name="Seed", description="Seed of every random decision", min=0, default=0)
    missing: EnumProperty(
        name="Missing frames",
        items=[
            ("error", "Error", "Stop when a frame of the range is not on disk"),
            ("hold", "Hold", "Use the closest earlier frame"),
            ("skip", "Skip", "Leave missing frames out"),
        ],
        default="error",
    )
    use_frame_range: BoolProperty(
        name="Custom frame range",
        description="Use Start/End instead of every frame of the sequence on disk",
        default=False,
    )
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=250)
    extra_args: StringProperty(
        name="Extra arguments",
        description="More `fireflakes run` flags, e.g. --velocity-unit voxels-per-time-unit --time-units-per-frame 1.2",
        default="",
    )
    binary_path: StringProperty(
        name="Binary override",
        description="The fireflakes executable for this call only (empty: the add-on preference)",
        default="",
        options={"SKIP_SAVE"},
    )
    import_result: BoolProperty(name="Import", description="Import the flakes when done", default=True)
    set_frame_range: BoolProperty(
        name="Set scene frame range",
        description="Set the scene's frame range to the flakes' frames on import",
        default=False,
    )
    use_instancer: BoolProperty(
        name="Add instancer",
        description="Add a Geometry Nodes modifier that instances an ico sphere per flake (scaled by radius)",
        default=False,
    )

    _run = None
    _timer = None
    _plan = None
    _total = 0

    # ---- planning ---------------------------------------------------------------------------

    def plan(self, context):
        """Check the inputs; returns (command, output path, sequence). Raises RunnerError."""
        if not self.filepath:
            raise runner.RunnerError("no fire cache chosen (filepath is empty)")
        src = bpy.path.abspath(self.filepath)
        try:
            seq = sequence.find_sequence(src)
        except sequence.SequenceError as e:
            raise runner.RunnerError(str(e)) from None
        if self.use_frame_range:
            first, last = self.frame_start, self.frame_end
        else:
            first, last = seq.first, seq.last
            gaps = seq.missing
            if gaps and self.missing == "error":
                shown = ", ".join(str(f) for f in gaps[:8]) + (" …" if len(gaps) > 8 else "")
                raise runner.RunnerError(
                    f"{seq.houdini_pattern}: frames {shown} of {first}-{last} are not on disk "
                    "(set Missing frames to Hold or Skip)"
                )
        out_dir = self.output_dir.strip()
        if not out_dir:
            raise runner.RunnerError("no output folder (output_dir is empty)")
        if out_dir.startswith("//") and not bpy.data.filepath:
            raise runner.RunnerError(
                f"output folder {out_dir!r} is relative to the .blend file, which is not saved: "
                "save the file or choose an absolute folder"
            )
        out_dir = os.path.abspath(bpy.path.abspath(out_dir))
        binary = runner.resolve_binary(self.binary_path.strip() or preferred_binary(context))
        try:
            os.makedirs(out_dir, exist_ok=True)
        except OSError as e:
            raise runner.RunnerError(f"output folder {out_dir}: {e.strerror}") from None
        output = os.path.join(out_dir, runner.OUTPUT_NAME)
        cmd = runner.build_command(binary, seq.pattern, first, last, output, method=self.method,
                                   amount=self.amount, seed=self.seed, missing=self.missing,
                                   extra_args=self.extra_args)
        return cmd, output, seq

    # ---- entry points -----------------------------------------------------------------------

    def invoke(self, context, event):
        if not self.filepath:
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def execute(self, context):
        try:
            cmd, output, seq = self.plan(context)
        except runner.RunnerError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self._plan = (cmd, output, seq)
        interactive = not bpy.app.background and context.window is not None
        log(f"fireflakes: {seq.houdini_pattern} frames {cmd[cmd.index('--frames') + 1]} -> {output}")
        if not interactive:
            return self.run_blocking(context)
        try:
            self._run = runner.Run(cmd)
        except runner.RunnerError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 1)
        self._total = 0
        wm.modal_handler_add(self)
        self.status(context, "starting")
        return {"RUNNING_MODAL"}

    # ---- background: synchronous --------------------------------------------------------------

    def run_blocking(self, context):
        cmd, output, _ = self._plan
        try:
            run = runner.Run(cmd)
        except runner.RunnerError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        try:
            while True:
                code = run.poll()
                for kind, line in run.events():
                    if kind == "progress":
                        log(f"fireflakes: {line}")
                if code is not None:
                    break
                time.sleep(0.05)
            for kind, line in run.events():
                if kind == "progress":
                    log(f"fireflakes: {line}")
        except KeyboardInterrupt:
            run.cancel()
            self.report({"ERROR"}, "fireflakes: interrupted; the run was stopped")
            return {"CANCELLED"}
        return self.finish(context, run, code)

    # ---- interactive: modal ---------------------------------------------------------------------

    def status(self, context, text):
        if context.workspace is not None:
            context.workspace.status_text_set(f"fireflakes: {text} — Esc to cancel" if text else None)

    def modal(self, context, event):
        run = self._run
        if event.type == "ESC" and event.value == "PRESS":
            run.cancel()
            self.cleanup(context)
            self.report({"WARNING"}, "fireflakes: cancelled; the run was stopped")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        run.events()
        done, total = run.progress
        if total:
            wm = context.window_manager
            if total != self._total:
                wm.progress_begin(0, total)
                self._total = total
            wm.progress_update(done)
            detail = f" ({run.detail})" if run.detail else ""
            self.status(context, f"{done}/{total} {run.what or 'steps'}{detail}")
        code = run.poll()
        if code is None:
            return {"PASS_THROUGH"}
        self.cleanup(context)
        result = self.finish(context, run, code)
        if "FINISHED" in result:
            bpy.ops.ed.undo_push(message="fireflakes generate")
        return result

    def cancel(self, context):
        # Blender calls this when the modal operator is stopped from outside (e.g. file closed)
        if self._run is not None:
            self._run.cancel()
        self.cleanup(context)

    def cleanup(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        self.status(context, None)

    # ---- both ---------------------------------------------------------------------------------

    def finish(self, context, run, code):
        cmd, output, seq = self._plan
        if code != 0:
            self.report({"ERROR"}, run.failure(code))
            return {"CANCELLED"}
        if not os.path.isfile(output) or os.path.getmtime(output) < run.started - 2.0:
            self.report({"ERROR"}, f"fireflakes exited 0 but did not write {output}")
            return {"CANCELLED"}
        if not self.import_result:
            self.report({"INFO"}, f"fireflakes: wrote {output}")
            return {"FINISHED"}
        try:
            obj = import_flakes(output, self.set_frame_range)
        except runner.RunnerError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        obj["fireflakes_input"] = seq.pattern
        obj["fireflakes_command"] = " ".join(cmd[1:])
        if self.use_instancer:
            add_instancer(obj)
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        frames = cmd[cmd.index("--frames") + 1]
        self.report({"INFO"}, f"fireflakes: {obj.name} from {seq.houdini_pattern} frames {frames} ({output})")
        return {"FINISHED"}

    # ---- UI ---------------------------------------------------------------------------------

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "output_dir")
        layout.prop(self, "method")
        row = layout.row()
        row.enabled = self.method == "neural"
        row.prop(self, "amount")
        layout.prop(self, "seed")
        layout.prop(self, "missing")
        layout.prop(self, "use_frame_range")
        if self.use_frame_range:
            col = layout.column(align=True)
            col.prop(self, "frame_start")
            col.prop(self, "frame_end")
        layout.prop(self, "extra_args")
        layout.prop(self, "set_frame_range")
        layout.prop(self, "use_instancer")


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def menu_import(self, context):
    self.layout.operator(FIREFLAKES_OT_generate.bl_idname, text="Fire flakes from VDB sequence (.vdb)")


CLASSES = (FIREFLAKES_AP_preferences, FIREFLAKES_OT_generate)


def register():
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister():
    runner.cancel_all()
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
