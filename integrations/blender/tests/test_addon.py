#!/usr/bin/env python3
"""End-to-end test of the Blender add-on under the `bpy` module (PyPI bpy==4.5.15).

    python3 integrations/blender/tests/test_addon.py --binary PATH \\
        --fixture ../shared/fixtures/mantaflow-plume/fire_0001.vdb --out DIR [--extra-args "..."]

Enables the package with addon_utils (so its preferences exist), sets the binary preference, then:
1. error paths: a missing binary, a file that is not part of a sequence, a run the tool rejects
   (a frame range past the files on disk) must each fail the operator with a message naming the
   cause (the tool's own stderr for the last);
2. the real run: `bpy.ops.fireflakes.generate` in background mode must return FINISHED and leave
   one POINTCLOUD object with a MeshSequenceCache modifier whose evaluated point count differs
   between two frames, with velocity (vector), temperature and age (float) attributes holding
   finite values, velocities pointing up (+Z) on average, and a working instancer modifier.

Exit 0 and a last line `N passed, 0 failed`; exit 1 naming each failed check; exit 77 (loudly) when
bpy cannot be imported.
"""
import argparse
import math
import os
import shutil
import sys
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
PKG_ROOT = os.path.dirname(HERE)  # integrations/blender
PKG = "fireflakes_blender"
SKIP = 77

results = []


def check(name, ok, detail=""):
    results.append((name, bool(ok), detail))
    print(f"{'ok  ' if ok else 'FAIL'} {name}{': ' + detail if detail else ''}", flush=True)
    return ok


def expect_error(name, fn, *needles):
    """fn() must raise RuntimeError (the operator's ERROR report) whose text has every needle."""
    try:
        res = fn()
    except RuntimeError as e:
        msg = str(e)
        missing = [n for n in needles if n not in msg]
        return check(name, not missing, f"error {msg!r}" + (f" lacks {missing}" if missing else ""))
    return check(name, False, f"no error; the operator returned {res}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--binary", required=True, help="the fireflakes executable")
    ap.add_argument("--fixture", required=True, help="one .vdb of a fire sequence")
    ap.add_argument("--out", required=True, help="scratch folder (created)")
    ap.add_argument("--extra-args", default="", help="more `fireflakes run` flags for the real run")
    ap.add_argument("--frames", default="", help="A-B: the real run's frame range (default: the sequence)")
    ap.add_argument("--method", default="neural", choices=["neural", "physics"])
    ap.add_argument("--require", default="velocity,temperature,age",
                    help="attributes the point cloud must carry (default velocity,temperature,age)")
    args = ap.parse_args()

    for p, what in ((args.binary, "--binary"), (args.fixture, "--fixture")):
        if not os.path.isfile(p):
            print(f"test_addon: {what} {p}: no such file", file=sys.stderr)
            return 2
    try:
        import bpy
        import addon_utils  # on sys.path once bpy is imported
    except ImportError as e:
        print("!" * 78, file=sys.stderr)
        print(f"test_addon: SKIPPED — the bpy module (PyPI bpy==4.5.15) cannot be imported: {e}", file=sys.stderr)
        print("!" * 78, file=sys.stderr)
        return SKIP

    os.makedirs(args.out, exist_ok=True)
    binary = os.path.abspath(args.binary)
    fixture = os.path.abspath(args.fixture)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sys.path.insert(0, PKG_ROOT)
    mod = addon_utils.enable(PKG, default_set=True, handle_error=lambda e: traceback.print_exception(e))
    if not check("add-on enables (register)", mod is not None and hasattr(bpy.types, "FIREFLAKES_OT_generate")):
        return finish()
    prefs = bpy.context.preferences.addons[PKG].preferences
    check("preference binary_path defaults to 'fireflakes'", prefs.binary_path == "fireflakes", prefs.binary_path)
    check("runs in background mode", bpy.app.background)
    gen = bpy.ops.fireflakes.generate

    # ---- error paths ------------------------------------------------------------------------
    prefs.binary_path = os.path.join(args.out, "no-such-dir", "fireflakes")
    expect_error("missing binary is an error naming it", lambda: gen(filepath=fixture, output_dir=args.out),
                 "binary not found", "no-such-dir")
    prefs.binary_path = binary

    lonely = os.path.join(args.out, "lonely")
    os.makedirs(lonely, exist_ok=True)
    single = os.path.join(lonely, os.path.basename(fixture))
    shutil.copyfile(fixture, single)
    expect_error("a lone frame is 'not part of a frame sequence'",
                 lambda: gen(filepath=single, output_dir=args.out), "not part of a frame sequence", single)

    from fireflakes_blender import sequence  # noqa: PLC0415

    seq = sequence.find_sequence(fixture)
    check("sequence found from one file", len(seq.frames) >= 2 and "#" in seq.pattern,
          f"{seq.pattern} frames {seq.first}-{seq.last}")
    past = seq.last + 3
    expect_error("a non-zero exit reports the code and the tool's stderr",
                 lambda: gen(filepath=fixture, output_dir=args.out, use_frame_range=True,
                             frame_start=seq.first, frame_end=past),
                 "exited with code", seq.path_for(seq.last + 1))

    # ---- the real run -----------------------------------------------------------------------
    kw = dict(filepath=fixture, output_dir=os.path.join(args.out, "run"), method=args.method, seed=7,
              amount=1.0, extra_args=args.extra_args, use_instancer=True)
    if args.frames:
        a, b = args.frames.split("-")
        kw.update(use_frame_range=True, frame_start=int(a), frame_end=int(b))
    before = set(bpy.data.objects)
    try:
        res = gen(**kw)
    except RuntimeError as e:
        check("operator finishes", False, str(e))
        return finish()
    if not check("operator returns FINISHED", res == {"FINISHED"}, str(res)):
        return finish()
    new = [o for o in bpy.data.objects if o not in before]
    clouds = [o for o in new if o.type == "POINTCLOUD"]
    if not check("one POINTCLOUD object imported", len(clouds) == 1, f"{[(o.name, o.type) for o in new]}"):
        return finish()
    obj = clouds[0]
    cache = [m for m in obj.modifiers if m.type == "MESH_SEQUENCE_CACHE"]
    check("MeshSequenceCache modifier (animated import)", len(cache) == 1, f"{[m.type for m in obj.modifiers]}")
    inst = [m for m in obj.modifiers if m.type == "NODES"]
    check("instancer modifier added", len(inst) == 1)
    output = os.path.join(kw["output_dir"], "flakes.usda")
    check("tool wrote flakes.usda", os.path.isfile(output), output)

    first = kw.get("frame_start", seq.first)
    last = kw.get("frame_end", seq.last)
    scene = bpy.context.scene
    for m in inst:
        m.show_viewport = False  # count the points, not the instances
    counts = {}
    stats = {}
    for f in range(first, last + 1):
        scene.frame_set(f)
        ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        counts[f] = len(ev.data.points) if ev.data is not None else 0
        if counts[f] and f not in stats:
            stats[f] = attribute_stats(ev)
    distinct = sorted(set(counts.values()))
    check("point count differs between frames", len(distinct) >= 2,
          f"counts {dict(list(counts.items())[:6])}{' …' if len(counts) > 6 else ''}")
    busy = max(counts, key=lambda f: counts[f])
    if not check("some frame has points", counts[busy] > 0):
        return finish()
    scene.frame_set(busy)
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    st = attribute_stats(ev)
    want = {"velocity": "FLOAT_VECTOR", "temperature": "FLOAT", "age": "FLOAT"}
    for name in [n for n in args.require.split(",") if n]:
        got = st["types"].get(name)
        ok = got is not None and (name not in want or got == want[name])
        check(f"attribute {name} ({want.get(name, 'any type')}) at frame {busy}", ok, f"got {got}")
    check(f"attribute values finite at frame {busy}", st["finite"], st.get("bad", ""))
    if "velocity" in st["types"]:
        mean = st["mean_world_velocity"]
        check("flakes rise: mean world velocity points +Z", mean[2] > 0 and abs(mean[2]) >= max(abs(mean[0]), abs(mean[1])),
              f"mean velocity {[round(x, 4) for x in mean]}")
    if "age" in st["types"]:
        check("age in [0, +inf) and not all zero", st["age_min"] >= 0 and st["age_max"] > 0,
              f"age {st['age_min']:.4g}..{st['age_max']:.4g}")
    for m in inst:
        m.show_viewport = True
    dg = bpy.context.evaluated_depsgraph_get()
    n_inst = sum(1 for i in dg.object_instances if i.is_instance and i.parent and i.parent.original == obj)
    check(f"instancer makes one instance per point at frame {busy}", n_inst == counts[busy],
          f"{n_inst} instances, {counts[busy]} points")

    addon_utils.disable(PKG)
    check("add-on disables (unregister)", not hasattr(bpy.types, "FIREFLAKES_OT_generate"))
    return finish()


def attribute_stats(ev):
    attrs = ev.data.attributes
    types = {a.name: a.data_type for a in attrs if not a.name.startswith(".")}
    out = {"types": types, "finite": True}
    for a in attrs:
        if a.name.startswith(".") or a.data_type not in ("FLOAT", "FLOAT_VECTOR"):
            continue
        key = "vector" if a.data_type == "FLOAT_VECTOR" else "value"
        n = len(a.data) * (3 if key == "vector" else 1)
        buf = [0.0] * n
        a.data.foreach_get(key, buf)
        if not all(math.isfinite(x) for x in buf):
            out["finite"] = False
            out["bad"] = f"{a.name} has a non-finite value"
        if a.name == "velocity" and n:
            rot = ev.matrix_world.to_3x3()
            import mathutils  # noqa: PLC0415

            acc = mathutils.Vector((0.0, 0.0, 0.0))
            for i in range(0, n, 3):
                acc += rot @ mathutils.Vector(buf[i:i + 3])
            out["mean_world_velocity"] = list(acc / (n // 3))
        if a.name == "age" and n:
            out["age_min"], out["age_max"] = min(buf), max(buf)
    return out


def finish():
    failed = [r for r in results if not r[1]]
    for name, _, detail in failed:
        print(f"test_addon: FAIL {name}{': ' + detail if detail else ''}", file=sys.stderr)
    print(f"{len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
