#!/usr/bin/env python3
"""Import a PLY file with Blender's own importer (bpy.ops.wm.ply_import) and print, as JSON, what
Blender kept: the object type, element counts and every attribute (name, data type, domain, the
first values) plus the colour attributes and the normals.

    python3 check_ply_import.py FILE.ply [--json OUT.json] [--values N] [--import-colors SRGB|LINEAR|NONE]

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
    print(f"check_ply_import: {msg}", file=sys.stderr)
    sys.exit(code)


def attribute_values(attr, n):
    """The first n values of a Blender attribute as plain lists."""
    out = []
    data = attr.data
    for i in range(min(n, len(data))):
        item = data[i]
        if attr.data_type in ("FLOAT_COLOR", "BYTE_COLOR"):
            v = list(item.color)
        elif attr.data_type in ("FLOAT_VECTOR", "FLOAT2", "INT32_2D", "QUATERNION"):
            v = list(item.vector) if hasattr(item, "vector") else list(item.value)
        else:
            v = item.value
        if isinstance(v, float):
            v = round(v, 6)
        elif isinstance(v, list):
            v = [round(x, 6) if isinstance(x, float) else x for x in v]
        out.append(v)
    return out


def inspect_object(obj, n_values):
    me = obj.data
    info = {
        "object_type": obj.type,
        "name": obj.name,
        "rotation_euler": [round(a, 6) for a in obj.rotation_euler],
        "matrix_world": [[round(x, 6) for x in row] for row in obj.matrix_world],
    }
    if obj.type == "MESH":
        info["vertices"] = len(me.vertices)
        info["edges"] = len(me.edges)
        info["faces"] = len(me.polygons)
        info["positions"] = [[round(c, 6) for c in v.co] for v in me.vertices[:n_values]]
        info["color_attributes"] = [
            {"name": c.name, "data_type": c.data_type, "domain": c.domain} for c in me.color_attributes
        ]
        active = me.color_attributes.active_color
        info["active_color"] = active.name if active else None
        info["has_custom_normals"] = bool(getattr(me, "has_custom_normals", False))
    attrs = {}
    for a in me.attributes:
        attrs[a.name] = {
            "data_type": a.data_type,
            "domain": a.domain,
            "internal": bool(a.is_internal),
            "required": bool(a.is_required),
            "values": attribute_values(a, n_values),
        }
    info["attributes"] = attrs
    return info


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--json", help="also write the JSON to this file")
    ap.add_argument("--values", type=int, default=3, help="values shown per attribute (default 3)")
    ap.add_argument("--import-colors", default="SRGB", choices=["SRGB", "LINEAR", "NONE"])
    args = ap.parse_args()
    if not os.path.isfile(args.file):
        die(f"{args.file}: no such file")
    try:
        import bpy  # noqa: PLC0415 (imported late so a missing bpy is reported, not a traceback)
    except ImportError as e:
        die(f"SKIPPED — the bpy module (PyPI bpy==4.5.15) cannot be imported: {e}", SKIP)

    bpy.ops.wm.read_factory_settings(use_empty=True)
    before = set(bpy.data.objects.keys())
    res = bpy.ops.wm.ply_import(filepath=os.path.abspath(args.file), import_colors=args.import_colors)
    if "FINISHED" not in res:
        die(f"{args.file}: Blender's PLY importer returned {sorted(res)}")
    new = [o for o in bpy.data.objects if o.name not in before]
    if len(new) != 1:
        die(f"{args.file}: expected one imported object, got {len(new)}")
    info = {"blender": bpy.app.version_string, "file": args.file, "import_colors": args.import_colors}
    info.update(inspect_object(new[0], args.values))
    text = json.dumps(info, sort_keys=True)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    sys.stdout.flush()
    print(text)


if __name__ == "__main__":
    main()
