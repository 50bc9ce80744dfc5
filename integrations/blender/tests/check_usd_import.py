#!/usr/bin/env python3
"""Import a USD stage with Blender's own importer (bpy.ops.wm.usd_import) and print, as JSON, what
arrives: each new object (type, transform, modifiers) and, for every frame asked for, the evaluated
point count, bounds and attributes (name, data type, domain, first values) of each point cloud.

    python3 check_usd_import.py FILE.usd[a|c] [--frames 1,5] [--json OUT.json] [--values N]
        [--expect-animated] [--expect-attrs velocity,temperature,age] [--expect-up z]

With --expect-* it is a check: exit 1 with a message naming what is wrong when the point cloud does
not have different point counts at the first two --frames (--expect-animated), lacks an attribute
(--expect-attrs), or does not land upright: --expect-up z means the stage's up axis must end up on
Blender's +Z (checked on the evaluated positions against the USD positions read with usd-core when
it is importable, else on the object's transform alone).

Needs the `bpy` module (PyPI bpy==4.5.15). Exit 0 with the JSON on the last stdout line; exit 2 on a
bad argument or a file Blender cannot import; exit 77 (loud message on stderr) when bpy cannot be
imported, so a caller can tell "not checked" from "checked and wrong".
"""
import argparse
import json
import os
import sys

SKIP = 77


def die(msg, code=2):
    print(f"check_usd_import: {msg}", file=sys.stderr)
    sys.exit(code)


def rnd(v):
    if isinstance(v, float):
        return round(v, 6)
    if isinstance(v, (list, tuple)):
        return [rnd(x) for x in v]
    return v


def values(attr, n):
    out = []
    for i in range(min(n, len(attr.data))):
        item = attr.data[i]
        if attr.data_type in ("FLOAT_COLOR", "BYTE_COLOR"):
            out.append(rnd(list(item.color)))
        elif attr.data_type in ("FLOAT_VECTOR", "FLOAT2"):
            out.append(rnd(list(item.vector)))
        elif attr.data_type == "QUATERNION":
            out.append(rnd(list(item.value)))
        else:
            v = item.value
            out.append(rnd(list(v) if not isinstance(v, (int, float, bool)) else v))
    return out


def geometry_info(data, n):
    """Points, bounds and attributes of an evaluated POINTCLOUD (or MESH) datablock."""
    info = {}
    attrs = {}
    pos = None
    for a in data.attributes:
        if a.name.startswith("."):
            continue
        attrs[a.name] = {"data_type": a.data_type, "domain": a.domain, "values": values(a, n)}
        if a.name == "position":
            pos = [tuple(d.vector) for d in a.data]
    info["count"] = len(pos) if pos is not None else 0
    if pos:
        info["bounds_min"] = rnd([min(p[k] for p in pos) for k in range(3)])
        info["bounds_max"] = rnd([max(p[k] for p in pos) for k in range(3)])
    info["attributes"] = attrs
    return info


def parse_frames(spec):
    out = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            out.append(int(part))
        except ValueError:
            die(f"--frames: {part!r} is not an integer frame")
    return out


def usd_positions(path, frame):
    """Positions and up axis of the first UsdGeomPoints read with usd-core, or None without pxr.

    Run in a child process: Blender's bpy carries its own USD libraries and the two must not share
    one interpreter."""
    import subprocess  # noqa: PLC0415

    code = (
        "import json,sys\n"
        "from pxr import Usd, UsdGeom\n"
        "s = Usd.Stage.Open(sys.argv[1])\n"
        "up = UsdGeom.GetStageUpAxis(s)\n"
        "for p in s.Traverse():\n"
        "    if p.IsA(UsdGeom.Points):\n"
        "        pts = UsdGeom.Points(p).GetPointsAttr().Get(float(sys.argv[2]))\n"
        "        xf = UsdGeom.Xformable(p).ComputeLocalToWorldTransform(float(sys.argv[2]))\n"
        "        pts = [xf.Transform(q) for q in (pts or [])]\n"
        "        print(json.dumps({'up': up, 'points': [list(q) for q in pts[:64]]}))\n"
        "        break\n"
    )
    try:
        r = subprocess.run([sys.executable, "-c", code, path, str(frame)], capture_output=True,
                           text=True, timeout=120, env=dict(os.environ, PYTHONPATH=""))
    except (OSError, subprocess.TimeoutExpired):
        return None
    if r.returncode != 0 or not r.stdout.strip():
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--frames", default="", help="comma list of frames to evaluate (default: start,end)")
    ap.add_argument("--json", help="also write the JSON to this file")
    ap.add_argument("--values", type=int, default=3, help="values shown per attribute (default 3)")
    ap.add_argument("--expect-animated", action="store_true")
    ap.add_argument("--expect-attrs", default="", help="comma list of attribute names that must exist")
    ap.add_argument("--expect-up", choices=["z"], help="the stage's up axis must land on Blender's +Z")
    ap.add_argument("--expect-rising", action="store_true",
                    help="the mean world-space velocity at the first --frames points along +Z "
                         "(rising embers: catches a stage whose points are not in its declared up axis)")
    args = ap.parse_args()
    if not os.path.isfile(args.file):
        die(f"{args.file}: no such file")
    try:
        import bpy  # noqa: PLC0415
    except ImportError as e:
        die(f"SKIPPED — the bpy module (PyPI bpy==4.5.15) cannot be imported: {e}", SKIP)

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    before = set(bpy.data.objects.keys())
    res = bpy.ops.wm.usd_import(filepath=os.path.abspath(args.file))
    if "FINISHED" not in res:
        die(f"{args.file}: Blender's USD importer returned {sorted(res)}")
    new = [o for o in bpy.data.objects if o.name not in before]
    frames = parse_frames(args.frames) if args.frames else [scene.frame_start, scene.frame_end]
    out = {
        "blender": bpy.app.version_string,
        "file": args.file,
        "scene_frame_range": [scene.frame_start, scene.frame_end],
        "fps": scene.render.fps / scene.render.fps_base,
        "objects": [],
    }
    for o in new:
        mods = []
        for m in o.modifiers:
            d = {"type": m.type, "name": m.name}
            if m.type == "MESH_SEQUENCE_CACHE":
                d.update(object_path=m.object_path, cache_file=m.cache_file.name if m.cache_file else None,
                         read_data=sorted(m.read_data), velocity_name=m.cache_file.velocity_name
                         if m.cache_file and hasattr(m.cache_file, "velocity_name") else None)
            mods.append(d)
        out["objects"].append({
            "name": o.name,
            "type": o.type,
            "parent": o.parent.name if o.parent else None,
            "matrix_world": rnd([list(r) for r in o.matrix_world]),
            "modifiers": mods,
            "frames": {},
        })
    for f in frames:
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        for o, rec in zip(new, out["objects"]):
            ev = o.evaluated_get(dg)
            if ev.type in ("POINTCLOUD", "MESH") and ev.data is not None:
                g = geometry_info(ev.data, args.values)
                g["matrix_world"] = rnd([list(r) for r in ev.matrix_world])
                rec["frames"][str(f)] = g
    text = json.dumps(out, sort_keys=True)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    print(text)

    problems = []
    clouds = [r for r in out["objects"] if r["type"] == "POINTCLOUD"]
    want_check = args.expect_animated or args.expect_attrs or args.expect_up or args.expect_rising
    if want_check and len(clouds) != 1:
        problems.append(f"expected one POINTCLOUD object, got types {[r['type'] for r in out['objects']]}")
    elif want_check:
        pc = clouds[0]
        if args.expect_animated:
            if len(frames) < 2:
                problems.append("--expect-animated needs two --frames")
            else:
                c = [pc["frames"][str(f)]["count"] for f in frames[:2]]
                if c[0] == c[1]:
                    problems.append(f"point count is {c[0]} at frames {frames[0]} and {frames[1]}: not animated")
                if not any(m["type"] == "MESH_SEQUENCE_CACHE" for m in pc["modifiers"]):
                    problems.append("no MeshSequenceCache modifier: the import is static")
        for name in [a for a in args.expect_attrs.split(",") if a]:
            for f in frames:
                if name not in pc["frames"][str(f)]["attributes"]:
                    problems.append(f"frame {f}: attribute {name!r} missing (have "
                                    f"{sorted(pc['frames'][str(f)]['attributes'])})")
        if args.expect_up:
            f = frames[0]
            ref = usd_positions(os.path.abspath(args.file), f)
            got = pc["frames"][str(f)]
            if ref is None:
                problems.append("--expect-up: usd-core (pxr) not importable; cannot compare positions")
            elif ref["points"] and got["count"]:
                # the stage's up component must become Blender's world Z
                k = {"Y": 1, "Z": 2}[ref["up"]]
                import mathutils  # noqa: PLC0415

                scene.frame_set(f)
                ob = bpy.data.objects[pc["name"]]
                ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
                m = ev.matrix_world
                pos = [m @ mathutils.Vector(d.vector) for d in ev.data.attributes["position"].data[:64]]
                bad = [(i, list(p), q) for i, (p, q) in enumerate(zip(pos, ref["points"]))
                       if abs(p.z - q[k]) > 1e-4 * max(1.0, abs(q[k]))]
                if bad:
                    i, p, q = bad[0]
                    problems.append(f"frame {f}: point {i} lands at {rnd(p)} in Blender; its USD "
                                    f"up ({ref['up']}) component {rnd(q[k])} is not on world Z "
                                    f"(USD point {rnd(q)})")
        if args.expect_rising:
            f = frames[0]
            scene.frame_set(f)
            ob = bpy.data.objects[pc["name"]]
            ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
            if "velocity" not in ev.data.attributes or not len(ev.data.attributes["velocity"].data):
                problems.append(f"--expect-rising: frame {f}: no velocity values")
            else:
                rot = ev.matrix_world.to_3x3()
                vs = [rot @ d.vector for d in ev.data.attributes["velocity"].data]
                mean = [sum(v[k] for v in vs) / len(vs) for k in range(3)]
                if not (mean[2] > 0 and abs(mean[2]) >= max(abs(mean[0]), abs(mean[1]))):
                    problems.append(f"frame {f}: mean world velocity {rnd(mean)} does not point up "
                                    f"(+Z): the points are not in the stage's declared up axis")
    if problems:
        for p in problems:
            print(f"check_usd_import: FAIL {args.file}: {p}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
