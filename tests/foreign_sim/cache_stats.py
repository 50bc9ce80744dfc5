#!/usr/bin/env python3
"""Per-frame born / died / alive / mean speed of a flake cache sequence (.geo ASCII or .ply binary LE
or ASCII), independent of fireflakes' own readers — the sanity check for ember_sim.py's caches.

  cache_stats.py PATTERN --frames A-B [--fps 24] [--json]

PATTERN uses $F4 / #### / %04d like ember_sim.py. The id attribute is `id`, else `flake_id`
(refused when neither exists or ids repeat within a frame). Speed is |v| when the cache has v
(`v` tuples / `vx vy vz`), otherwise from positions by central differences of the same id,
(P[f+1] - P[f-1]) * fps / 2, one-sided (forward/backward) where a neighbour frame lacks the id,
and 0 for a flake seen in a single frame only. "born" = ids not in the previous frame (all of the
first frame's), "died" = ids of the previous frame missing now. Exit 2 with the file named on error.
"""
import json
import sys

import numpy as np

sys.dont_write_bytecode = True
sys.path.insert(0, __import__("os").path.dirname(__file__))
from ember_sim import frame_path, parse_frames, Fail  # noqa: E402


def _kv(lst):
    return {lst[k]: lst[k + 1] for k in range(0, len(lst), 2)}


def read_geo(path):
    with open(path, "rb") as fh:
        data = fh.read()
    if data[:2] == b"\x1f\x8b":
        import gzip
        data = gzip.decompress(data)
    doc = json.loads(data.decode("utf-8"))
    top = _kv(doc)
    n = top["pointcount"]
    out = {}
    for a in _kv(top["attributes"]).get("pointattributes", []):
        head, body = _kv(a[0]), _kv(a[1])
        vals = _kv(body["values"])
        size = body.get("size", 1)
        if "tuples" in vals:
            arr = np.array(vals["tuples"], dtype=np.float64).reshape(n, size)
        elif "arrays" in vals:
            arr = np.array(vals["arrays"], dtype=np.float64).T.reshape(n, size)
        else:
            raise Fail("%s: attribute %s uses a layout this checker does not read" % (path, head["name"]))
        out[head["name"]] = arr
    return n, out


PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply(path):
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise Fail("%s: not a PLY file" % path)
    fmt, n, props = None, 0, []
    for line in data[:end].decode("ascii").splitlines()[1:]:
        w = line.split()
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            if w[1] != "vertex":
                raise Fail("%s: element %s (only a vertex element is read)" % (path, w[1]))
            n = int(w[2])
        elif w[0] == "property":
            props.append((w[2], PLY_TYPES[w[1]]))
    body = data[end + len(b"end_header\n"):]
    if fmt == "ascii":
        rec = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2) if n else np.zeros((0, len(props)))
        cols = {name: rec[:, k] for k, (name, _) in enumerate(props)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(name, order + t) for name, t in props])
        if len(body) != dt.itemsize * n:
            raise Fail("%s: body has %d bytes, header declares %d" % (path, len(body), dt.itemsize * n))
        rec = np.frombuffer(body, dtype=dt, count=n)
        cols = {name: rec[name].astype(np.float64) for name, _ in props}
    out = {"P": np.stack([cols["x"], cols["y"], cols["z"]], axis=1) if n else np.zeros((0, 3))}
    if all(c in cols for c in ("vx", "vy", "vz")):
        out["v"] = np.stack([cols["vx"], cols["vy"], cols["vz"]], axis=1)
    for name in ("id", "flake_id", "age", "temperature"):
        if name in cols:
            out[name] = cols[name].reshape(-1, 1)
    return n, out


def read(path):
    try:
        if path.lower().endswith((".geo", ".geo.gz")):
            n, a = read_geo(path)
        elif path.lower().endswith(".ply"):
            n, a = read_ply(path)
        else:
            raise Fail("%s: unknown extension (this checker reads .geo and .ply)" % path)
    except (OSError, ValueError, KeyError, IndexError) as e:
        raise Fail("%s: %s" % (path, e))
    key = "id" if "id" in a else "flake_id" if "flake_id" in a else None
    if key is None:
        raise Fail("%s: no id or flake_id attribute" % path)
    ids = a[key][:, 0].astype(np.int64)
    if len(np.unique(ids)) != len(ids):
        raise Fail("%s: ids repeat within the frame" % path)
    return {"n": n, "id": ids, "P": a["P"], "v": a.get("v"), "id_name": key}


def stats(pattern, frames, fps):
    caches = []
    for f in frames:
        c = read(frame_path(pattern, f))
        c["frame"] = f
        caches.append(c)
    rows = []
    prev = set()
    for k, c in enumerate(caches):
        ids = set(c["id"].tolist())
        if c["v"] is not None:
            speed = np.linalg.norm(c["v"], axis=1)
            how = "v"
        else:
            how = "central differences"
            speed = np.zeros(c["n"])
            pos = {}
            for j in (k - 1, k + 1):
                if 0 <= j < len(caches):
                    pos[j] = dict(zip(caches[j]["id"].tolist(), caches[j]["P"]))
            for i, (fid, p) in enumerate(zip(c["id"].tolist(), c["P"])):
                a, b = pos.get(k - 1, {}).get(fid), pos.get(k + 1, {}).get(fid)
                if a is not None and b is not None:
                    speed[i] = np.linalg.norm(b - a) * fps / 2
                elif b is not None:
                    speed[i] = np.linalg.norm(b - p) * fps
                elif a is not None:
                    speed[i] = np.linalg.norm(p - a) * fps
        rows.append({"frame": c["frame"], "born": len(ids - prev), "died": len(prev - ids),
                     "alive": c["n"], "mean_speed": float(speed.mean()) if c["n"] else 0.0,
                     "speed_from": how, "id_attribute": c["id_name"]})
        prev = ids
    return rows


def main(argv):
    import argparse
    ap = argparse.ArgumentParser(prog="cache_stats.py")
    ap.add_argument("pattern")
    ap.add_argument("--frames", required=True)
    ap.add_argument("--fps", type=float, default=24.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        rows = stats(a.pattern, parse_frames(a.frames), a.fps)
    except Fail as e:
        print("cache_stats: error: %s" % e, file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(rows))
    else:
        print("frame  born  died  alive  mean_speed  (speed from %s, id attribute %s)"
              % (rows[0]["speed_from"], rows[0]["id_attribute"]))
        for r in rows:
            print("%5d %5d %5d %6d  %10.4f" % (r["frame"], r["born"], r["died"], r["alive"], r["mean_speed"]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
