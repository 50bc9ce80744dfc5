#!/usr/bin/env python3
"""A "foreign" ember simulator for fireflakes' train-from-caches tests (issue 17).

It is deliberately NOT the tool's physics method (src/emit.rs, src/advect.rs, docs/physics.md): it
plays the part of a studio's own solver (a Houdini POP network, an EmberGen export, ...), whose
caches `fireflakes train --fire ... --flakes ...` has to learn. The rules (docs: README.md here):

Birth, per voxel and frame f (fire values are the frame's, trilinear/voxel values in grid index
space):
    density > 0  and  flame_f >= --birth-flame
    [with --birth-rise R also  flame_f - flame_{f-1} > R   (flame := 0 before the first frame)]
    count  n ~ Poisson(--birth-rate * flame_f)          (expected births proportional to the flame)
    position  p = voxel centre + U(-1/2, 1/2)^3 voxels  (jittered in the voxel)
    sub-frame birth: substep s_b ~ U{0 .. S-1}; the flake is simulated for the last S - s_b substeps
    v0 = u(p) + --eject * flame_f * n_hat,   n_hat uniform on the unit sphere (ejection kick)
    t0 = --temperature-scale * T(p)   (T: the fire's temperature/heat grid)
    life = --max-age * (1 - --life-spread * U)

Motion, S = --substeps fixed substeps of h = dt/S per frame, dt = 1/fps, explicit (forward) Euler,
the fire of the current frame, fire velocity u(p) trilinear from cell centres (0 outside the grids):
    a  = (u(p) - v) / tau  +  L * exp(-age / tau_L) * up  -  g * up
    p <- p + h v ;  v <- v + h a ;  t <- t (1 - h / tau_T) ;  age <- age + h
    (tau = --tau, L = --lift, tau_L = --lift-decay, g = --gravity, tau_T = --cool-time)

Death, after a frame's motion: age >= life, or p outside the domain (the union over the whole
sequence of the grids' active boxes, grown by --domain-padding voxels), or a non-finite state.

Per frame the caches hold the flakes alive at the end of frame f, ordered by id:
    P (world), v (world units/s; omitted with --no-velocity), id (or flake_id with --id-name
    flake_id), age (s), life (s), pscale (world), temperature.
One file per frame and per --output pattern; the extension picks the format: .geo (Houdini ASCII
JSON geometry) or .ply (binary little-endian PLY).

Units of the fire velocity: --units fireflakes (world units per second: fireflakes' built-in scenes,
Houdini, EmberGen) or --units mantaflow (grid cells per solver time unit, --time-units-per-frame
time units per frame: world/s = vel * voxel * time_units_per_frame * fps).

Deterministic: the random numbers of frame f come from numpy's PCG64 seeded with (--seed, f), in a
fixed order (voxel order z-major/y/x, then per flake); the same inputs and seed give the same bytes.

Exit status: 0 success, 2 bad flag or bad input (the message names the flag, file, frame or grid).
"""

import argparse
import glob
import json
import math
import os
import re
import struct
import sys
import time

import numpy as np

try:
    import pyopenvdb as vdb
except ImportError:  # pragma: no cover - reported as a usage error below
    vdb = None

VERSION = "foreign-ember-sim 1"


class Fail(Exception):
    """A user-facing error: printed as `ember_sim: error: ...`, exit status 2."""


# ----------------------------------------------------------------------------------------------
# frame patterns ($F4, $F, ####, %04d, %d, @@@)

_TOKEN = re.compile(r"\$F(\d*)|(#+)|%(0?\d*)d|(@+)")


def frame_path(pattern, frame):
    def sub(m):
        if m.group(0).startswith("$F"):
            w = int(m.group(1) or 0)
        elif m.group(2):
            w = len(m.group(2))
        elif m.group(4):
            w = len(m.group(4))
        else:
            w = int(m.group(3) or 0)
        s = str(abs(frame)).zfill(w)
        return ("-" if frame < 0 else "") + s

    return _TOKEN.sub(sub, pattern, count=1)


def has_token(pattern):
    return _TOKEN.search(pattern) is not None


def frames_on_disk(pattern):
    m = _TOKEN.search(pattern)
    if m is None:
        raise Fail("--input %s: the pattern has no frame token ($F4, ####, %%04d)" % pattern)
    head, tail = pattern[: m.start()], pattern[m.end():]
    rx = re.compile(re.escape(os.path.basename(head)) + r"(-?\d+)" + re.escape(tail) + r"$")
    out = []
    for p in glob.glob(glob.escape(head) + "*" + glob.escape(tail)):
        mm = rx.search(os.path.basename(p)) if os.path.dirname(p) == os.path.dirname(head) else None
        if mm and frame_path(pattern, int(mm.group(1))) == p:
            out.append(int(mm.group(1)))
    return sorted(set(out))


def parse_frames(text):
    out = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(-?\d+)(?:\s*-\s*(-?\d+)(?:x(\d+))?)?\s*", part)
        if not m:
            raise Fail("--frames %r: expected A-B, A-BxN or a comma list" % text)
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        step = int(m.group(3) or 1)
        if b < a or step < 1:
            raise Fail("--frames %r: empty range %s" % (text, part.strip()))
        out.extend(range(a, b + 1, step))
    if len(set(out)) != len(out) or out != sorted(out):
        raise Fail("--frames %r: frames must increase" % text)
    return out


# ----------------------------------------------------------------------------------------------
# reading the fire

ROLES = {
    "density": ["density"],
    "temperature": ["temperature", "heat", "temp"],
    "flame": ["flame", "flames", "fire"],
    "vel": ["vel", "velocity", "v"],
}


def grid_names(path, frame):
    try:
        metas = vdb.readAllGridMetadata(path)
    except Exception as e:  # OpenVDB raises IOError/KeyError/RuntimeError
        raise Fail("%s (frame %d): cannot read the VDB file: %s" % (path, frame, e))
    return {g.name: g for g in metas}


def pick(names, role, path, frame):
    for n in ROLES[role]:
        if n in names:
            return n
    raise Fail("%s (frame %d): no %s grid (looked for %s; the file has %s)"
               % (path, frame, role, "/".join(ROLES[role]), ", ".join(sorted(names)) or "no grids"))


class Sequence:
    """Reads every frame's grids into one dense box common to the whole sequence."""

    def __init__(self, pattern, frames, args):
        self.pattern = pattern
        self.frames = frames
        lo = np.array([2**31] * 3)
        hi = np.array([-2**31] * 3)
        self.names = {}
        xf = None
        for f in frames:
            path = frame_path(pattern, f)
            if not os.path.exists(path):
                raise Fail("%s (frame %d): fire frame missing" % (path, f))
            metas = grid_names(path, f)
            roles = {r: pick(metas, r, path, f) for r in ROLES}
            self.names[f] = roles
            for r, n in roles.items():
                g = metas[n]
                md = g.metadata
                if "file_bbox_min" not in md:
                    continue
                a, b = np.array(md["file_bbox_min"]), np.array(md["file_bbox_max"])
                if (b < a).any():
                    continue  # empty grid
                lo = np.minimum(lo, a)
                hi = np.maximum(hi, b)
            # transform of the frame's density grid (all grids must share it)
            for r, n in roles.items():
                t = metas[n].transform
                vs = t.voxelSize()
                org = t.indexToWorld((0, 0, 0))
                one = t.indexToWorld((1, 1, 1))
                key = (tuple(round(x, 12) for x in vs), tuple(round(x, 12) for x in org))
                if abs(vs[0] - vs[1]) > 1e-9 * vs[0] or abs(vs[0] - vs[2]) > 1e-9 * vs[0]:
                    raise Fail("%s (frame %d): grid %s has a non-uniform voxel size %s" % (path, f, n, vs))
                if any(abs(one[k] - org[k] - vs[k]) > 1e-7 * vs[k] for k in range(3)):
                    raise Fail("%s (frame %d): grid %s has a rotated transform" % (path, f, n))
                if xf is None:
                    xf = key
                elif key != xf:
                    raise Fail("%s (frame %d): grid %s's transform (voxel %s, origin %s) differs "
                               "from the first frame's" % (path, f, n, key[0], key[1]))
        if (hi < lo).any():
            raise Fail("%s: every grid of frames %d-%d is empty" % (pattern, frames[0], frames[-1]))
        self.voxel = xf[0][0]
        self.origin = np.array(xf[1])
        # one voxel more on +x/+y/+z for staggered velocities
        self.lo = lo.astype(np.int64)
        self.shape = tuple(int(x) for x in (hi - lo + 2))
        pad = args.domain_padding
        self.domain_lo = self.origin + (lo - 0.5 - pad) * self.voxel
        self.domain_hi = self.origin + (hi + 0.5 + pad) * self.voxel
        if args.units == "mantaflow":
            self.vel_factor = self.voxel * args.time_units_per_frame * args.fps
        else:
            self.vel_factor = 1.0

    def read(self, f):
        path = frame_path(self.pattern, f)
        roles = self.names[f]
        out = {}
        for r in ("density", "temperature", "flame"):
            try:
                g = vdb.read(path, roles[r])
            except Exception as e:
                raise Fail("%s (frame %d): grid %s: %s" % (path, f, roles[r], e))
            if g.valueTypeName not in ("float", "double"):
                raise Fail("%s (frame %d): grid %s is %s, expected a float grid"
                           % (path, f, roles[r], g.valueTypeName))
            a = np.zeros(self.shape, np.float32)
            g.copyToArray(a, ijk=tuple(int(x) for x in self.lo))
            out[r] = a
        try:
            g = vdb.read(path, roles["vel"])
        except Exception as e:
            raise Fail("%s (frame %d): grid %s: %s" % (path, f, roles["vel"], e))
        if not g.valueTypeName.startswith("vec3"):
            raise Fail("%s (frame %d): grid %s is %s, expected a vec3 grid"
                       % (path, f, roles["vel"], g.valueTypeName))
        a = np.zeros(self.shape + (3,), np.float32)
        g.copyToArray(a, ijk=tuple(int(x) for x in self.lo))
        if g.gridClass == "staggered":
            # MAC: component c of voxel (i,j,k) sits on its lower c face; centre = mean of both faces
            c = a.copy()
            c[:-1, :, :, 0] = 0.5 * (a[:-1, :, :, 0] + a[1:, :, :, 0])
            c[:, :-1, :, 1] = 0.5 * (a[:, :-1, :, 1] + a[:, 1:, :, 1])
            c[:, :, :-1, 2] = 0.5 * (a[:, :, :-1, 2] + a[:, :, 1:, 2])
            a = c
        a *= np.float32(self.vel_factor)
        out["vel"] = a
        for r, arr in out.items():
            if not np.isfinite(arr).all():
                bad = np.argwhere(~np.isfinite(arr))[0][:3] + self.lo
                raise Fail("%s (frame %d): grid %s has a non-finite value at voxel %s"
                           % (path, f, roles[r], tuple(int(x) for x in bad)))
        # packed field for sampling: [ux, uy, uz, T], zero-padded by one voxel on every side
        pk = np.zeros((self.shape[0] + 2, self.shape[1] + 2, self.shape[2] + 2, 4), np.float64)
        pk[1:-1, 1:-1, 1:-1, :3] = out["vel"]
        pk[1:-1, 1:-1, 1:-1, 3] = out["temperature"]
        out["packed"] = pk
        return out

    def to_index(self, p):
        """World positions → continuous index coordinates relative to the dense box."""
        return (p - self.origin) / self.voxel - self.lo


def sample(packed, q):
    """Trilinear sample of the packed [u, T] field at box-relative index coordinates q (N×3);
    voxel centres on integer coordinates, zero beyond the box."""
    s = np.asarray(packed.shape[:3]) - 1
    x = np.clip(q + 1.0, 0.0, s - 1e-6)  # +1: the zero pad; clamping lands in the zero border
    i0 = np.floor(x).astype(np.int64)
    w = x - i0
    out = np.zeros((q.shape[0], packed.shape[3]))
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1.0 - w[:, 0]
        for dy in (0, 1):
            wy = w[:, 1] if dy else 1.0 - w[:, 1]
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1.0 - w[:, 2]
                out += (wx * wy * wz)[:, None] * packed[i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz]
    far = ~np.isfinite(q).all(axis=1)
    out[far] = 0.0
    return out


# ----------------------------------------------------------------------------------------------
# the simulation


class State:
    def __init__(self):
        self.p = np.zeros((0, 3))
        self.v = np.zeros((0, 3))
        self.t = np.zeros(0)
        self.age = np.zeros(0)
        self.life = np.zeros(0)
        self.pscale = np.zeros(0)
        self.id = np.zeros(0, np.int64)

    def keep(self, m):
        for k in ("p", "v", "t", "age", "life", "pscale", "id"):
            setattr(self, k, getattr(self, k)[m])

    def append(self, **cols):
        for k, v in cols.items():
            setattr(self, k, np.concatenate([getattr(self, k), v]))


def births(seq, fire, prev_flame, frame, args, rng):
    """Returns the newborns' (p, v, t, life, pscale, start_substep) in voxel order."""
    fl = fire["flame"]
    rise = fl - prev_flame
    ok = (fire["density"] > 0) & (fl >= args.birth_flame)
    if args.birth_rise is not None:
        ok &= rise > args.birth_rise
    # voxel order: z-major, then y, then x (as the arrays are [x, y, z], transpose for z-major)
    idx = np.argwhere(ok.transpose(2, 1, 0))[:, ::-1]  # (i, j, k) in z-major order
    flame = fl[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64)
    n = rng.poisson(args.birth_rate * flame)
    vox = np.repeat(idx, n, axis=0)
    flame_at = np.repeat(flame, n)
    m = vox.shape[0]
    q = vox + rng.uniform(-0.5, 0.5, size=(m, 3))
    p = seq.origin + (q + seq.lo) * seq.voxel
    smp = sample(fire["packed"], q)
    d = rng.normal(size=(m, 3))
    nrm = np.linalg.norm(d, axis=1, keepdims=True)
    nrm[nrm == 0] = 1.0
    v = smp[:, :3] + args.eject * flame_at[:, None] * d / nrm
    t = args.temperature_scale * smp[:, 3]
    life = args.max_age * (1.0 - args.life_spread * rng.uniform(size=m))
    pscale = args.pscale * seq.voxel * np.exp(0.25 * rng.normal(size=m))
    start = rng.integers(0, args.substeps, size=m)
    return p, v, t, life, pscale, start, int(ok.sum())


def advance(seq, fire, st, start, args):
    """One frame of motion; flake k moves only in substeps s >= start[k]."""
    S = args.substeps
    h = 1.0 / (args.fps * S)
    up = np.array(args.up, dtype=np.float64)
    for s in range(S):
        m = start <= s
        if not m.any():
            continue
        p, v = st.p[m], st.v[m]
        age = st.age[m]
        u = sample(fire["packed"], seq.to_index(p))[:, :3]
        lift = args.lift * np.exp(-age / args.lift_decay) - args.gravity
        a = (u - v) / args.tau + lift[:, None] * up
        st.p[m] = p + h * v
        st.v[m] = v + h * a
        st.t[m] = st.t[m] * (1.0 - h / args.cool_time)
        st.age[m] = age + h


def run(args):
    if vdb is None:
        raise Fail("python module pyopenvdb is missing (Debian: apt-get install python3-openvdb)")
    frames = parse_frames(args.frames) if args.frames else frames_on_disk(args.input)
    if not frames:
        raise Fail("--input %s: no frames on disk" % args.input)
    outs = []
    for o in args.output:
        if not has_token(o) and len(frames) > 1:
            raise Fail("--output %s: the pattern has no frame token ($F4, ####, %%04d)" % o)
        low = o.lower()
        if low.endswith(".geo"):
            outs.append((o, write_geo))
        elif low.endswith(".ply"):
            outs.append((o, write_ply))
        else:
            raise Fail("--output %s: unknown format (this simulator writes .geo and .ply)" % o)
    seq = Sequence(args.input, frames, args)
    st = State()
    next_id = args.first_id
    prev_flame = np.zeros(seq.shape, np.float32)
    stats = []
    t0 = time.perf_counter()
    for f in frames:
        fire = seq.read(f)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([args.seed, f & 0xFFFFFFFF])))
        p, v, t, life, pscale, start_new, candidates = births(seq, fire, prev_flame, f, args, rng)
        nb = p.shape[0]
        ids = np.arange(next_id, next_id + nb, dtype=np.int64)
        next_id += nb
        if next_id > 2**31:
            raise Fail("frame %d: flake ids overflow int32 (--first-id %d)" % (f, args.first_id))
        start = np.concatenate([np.zeros(st.p.shape[0], np.int64), start_new])
        st.append(p=p, v=v, t=t, age=np.zeros(nb), life=life, pscale=pscale, id=ids)
        advance(seq, fire, st, start, args)
        fin = np.isfinite(st.p).all(axis=1) & np.isfinite(st.v).all(axis=1) & np.isfinite(st.t)
        inside = ((st.p >= seq.domain_lo) & (st.p <= seq.domain_hi)).all(axis=1)
        alive = fin & inside & (st.age < st.life)
        died = int((~alive).sum())
        st.keep(alive)
        prev_flame = fire["flame"]
        for pat, writer in outs:
            writer(frame_path(pat, f), st, f, args)
        speed = np.linalg.norm(st.v, axis=1)
        rec = {
            "frame": f,
            "born": nb,
            "died": died,
            "alive": int(st.p.shape[0]),
            "mean_speed": float(speed.mean()) if speed.size else 0.0,
            "mean_temperature": float(st.t.mean()) if st.t.size else 0.0,
            "birth_voxels": candidates,
        }
        stats.append(rec)
        if not args.quiet:
            print("frame %d: born %d died %d alive %d mean speed %.4f" %
                  (f, nb, died, rec["alive"], rec["mean_speed"]), file=sys.stderr)
    if args.stats:
        doc = {
            "producer": VERSION,
            "input": args.input,
            "frames": [frames[0], frames[-1]],
            "seed": args.seed,
            "params": {k: getattr(args, k) for k in PARAMS},
            "voxel_size": seq.voxel,
            "domain": [list(seq.domain_lo), list(seq.domain_hi)],
            "velocity_factor": seq.vel_factor,
            "total_born": int(sum(r["born"] for r in stats)),
            "seconds": time.perf_counter() - t0,
            "per_frame": stats,
        }
        tmp = args.stats + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(doc, fh, indent=1)
        os.replace(tmp, args.stats)
    return stats


# ----------------------------------------------------------------------------------------------
# writers (atomic: temp file + rename)


def _atomic(path, data):
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp%d" % os.getpid()
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def _columns(st, args):
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)
    cols = [("P", 3, f32(st.p))]
    if not args.no_velocity:
        cols.append(("v", 3, f32(st.v)))
    cols.append((args.id_name, 1, st.id.astype(np.int32)))
    cols += [("age", 1, f32(st.age)), ("life", 1, f32(st.life)),
             ("pscale", 1, f32(st.pscale)), ("temperature", 1, f32(st.t))]
    for name, _, a in cols:
        if a.dtype == np.float32 and not np.isfinite(a).all():
            raise Fail("attribute %s is not finite" % name)
    return cols


def _num(a):
    """Shortest round-tripping text of each f32 / int (numpy's unique repr), JSON-safe."""
    if a.dtype == np.int32:
        return [str(int(x)) for x in a]
    return [np.format_float_positional(x, unique=True, trim="-") if abs(x) >= 1e-4 or x == 0
            else np.format_float_scientific(x, unique=True, trim="-") for x in a]


def write_geo(path, st, frame, args):
    """Houdini ASCII JSON geometry, points only (tokens as Houdini 19.5 writes them)."""
    cols = _columns(st, args)
    n = st.p.shape[0]
    p = cols[0][2]
    bounds = [0.0] * 6 if n == 0 else [float(p[:, 0].min()), float(p[:, 0].max()),
                                       float(p[:, 1].min()), float(p[:, 1].max()),
                                       float(p[:, 2].min()), float(p[:, 2].max())]
    names = ", ".join(c[0] for c in cols)
    L = []
    L.append("[")
    L.append('\t"fileversion","19.5.569",')
    L.append('\t"hasindex",false,')
    L.append('\t"pointcount",%d,' % n)
    L.append('\t"vertexcount",0,')
    L.append('\t"primitivecount",0,')
    L.append('\t"info",{')
    L.append('\t\t"software":"%s",' % VERSION)
    L.append('\t\t"artist":"fireflakes tests",')
    L.append('\t\t"time":%s,' % repr((frame - 1) / args.fps))
    L.append('\t\t"bounds":[%s],' % ",".join(repr(b) for b in bounds))
    L.append('\t\t"primcount_summary":"",')
    L.append('\t\t"attribute_summary":"     %d point attributes:\\t%s\\n"' % (len(cols), names))
    L.append("\t},")
    L.append('\t"topology",[')
    L.append('\t\t"pointref",[')
    L.append('\t\t\t"indices",[]')
    L.append("\t\t]")
    L.append("\t],")
    L.append('\t"attributes",[')
    L.append('\t\t"pointattributes",[')
    blocks = []
    for name, size, a in cols:
        typeinfo = {"P": "point", "v": "vector"}.get(name)
        opts = ('{\n\t\t\t\t\t\t"type":{\n\t\t\t\t\t\t\t"type":"string",\n\t\t\t\t\t\t\t"value":"%s"\n'
                '\t\t\t\t\t\t}\n\t\t\t\t\t}' % typeinfo) if typeinfo else "{\n\t\t\t\t\t}"
        storage = "int32" if a.dtype == np.int32 else "fpreal32"
        dstorage = "int32" if a.dtype == np.int32 else "fpreal64"
        default = "1" if name == "pscale" else "0"
        if size == 3:
            flat = _num(a.reshape(-1))
            data = '"tuples",[%s]' % ",".join(
                "[%s,%s,%s]" % (flat[3 * k], flat[3 * k + 1], flat[3 * k + 2]) for k in range(n))
        else:
            data = '"arrays",[[%s]]' % ",".join(_num(a))
        blocks.append(
            "\t\t\t[\n"
            "\t\t\t\t[\n"
            '\t\t\t\t\t"scope","public",\n'
            '\t\t\t\t\t"type","numeric",\n'
            '\t\t\t\t\t"name","%s",\n'
            '\t\t\t\t\t"options",%s\n'
            "\t\t\t\t],\n"
            "\t\t\t\t[\n"
            '\t\t\t\t\t"size",%d,\n'
            '\t\t\t\t\t"storage","%s",\n'
            '\t\t\t\t\t"defaults",[\n'
            '\t\t\t\t\t\t"size",1,\n'
            '\t\t\t\t\t\t"storage","%s",\n'
            '\t\t\t\t\t\t"values",[%s]\n'
            "\t\t\t\t\t],\n"
            '\t\t\t\t\t"values",[\n'
            '\t\t\t\t\t\t"size",%d,\n'
            '\t\t\t\t\t\t"storage","%s",\n'
            "\t\t\t\t\t\t%s\n"
            "\t\t\t\t\t]\n"
            "\t\t\t\t]\n"
            "\t\t\t]" % (name, opts, size, storage, dstorage, default, size, storage, data))
    L.append(",\n".join(blocks))
    L.append("\t\t]")
    L.append("\t],")
    L.append('\t"primitives",[]')
    L.append("]")
    _atomic(path, ("\n".join(L) + "\n").encode("ascii"))


def write_ply(path, st, frame, args):
    """Binary little-endian PLY, one vertex element: x y z [vx vy vz] id age life pscale temperature."""
    cols = _columns(st, args)
    n = st.p.shape[0]
    props = []
    dt = []
    for name, size, a in cols:
        if name == "P":
            for c in "xyz":
                props.append("property float %s" % c)
                dt.append((c, "<f4"))
        elif name == "v":
            for c in ("vx", "vy", "vz"):
                props.append("property float %s" % c)
                dt.append((c, "<f4"))
        elif a.dtype == np.int32:
            props.append("property int %s" % name)
            dt.append((name, "<i4"))
        else:
            props.append("property float %s" % name)
            dt.append((name, "<f4"))
    rec = np.zeros(n, dtype=dt)
    for name, size, a in cols:
        if name == "P":
            rec["x"], rec["y"], rec["z"] = a[:, 0], a[:, 1], a[:, 2]
        elif name == "v":
            rec["vx"], rec["vy"], rec["vz"] = a[:, 0], a[:, 1], a[:, 2]
        else:
            rec[name] = a
    header = ("ply\nformat binary_little_endian 1.0\ncomment %s frame %d fps %s\n"
              "element vertex %d\n%s\nend_header\n"
              % (VERSION, frame, repr(float(args.fps)), n, "\n".join(props)))
    _atomic(path, header.encode("ascii") + rec.tobytes())


# ----------------------------------------------------------------------------------------------
# command line

PARAMS = ["units", "time_units_per_frame", "fps", "substeps", "birth_flame", "birth_rise",
          "birth_rate", "eject", "temperature_scale", "max_age", "life_spread", "pscale", "tau",
          "lift", "lift_decay", "gravity", "cool_time", "up", "domain_padding", "no_velocity",
          "id_name", "first_id"]


def positive(name):
    def f(s):
        try:
            x = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError("%s: %r is not a number" % (name, s))
        if not (math.isfinite(x) and x > 0):
            raise argparse.ArgumentTypeError("%s: must be a positive finite number, got %r" % (name, s))
        return x
    return f


def nonneg(name):
    def f(s):
        try:
            x = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError("%s: %r is not a number" % (name, s))
        if not (math.isfinite(x) and x >= 0):
            raise argparse.ArgumentTypeError("%s: must be a finite number >= 0, got %r" % (name, s))
        return x
    return f


def finite(name):
    def f(s):
        try:
            x = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError("%s: %r is not a number" % (name, s))
        if not math.isfinite(x):
            raise argparse.ArgumentTypeError("%s: must be finite, got %r" % (name, s))
        return x
    return f


def vec3(s):
    try:
        v = [float(x) for x in s.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v) or sum(x * x for x in v) == 0:
        raise argparse.ArgumentTypeError("--up: expected a non-zero vector X,Y,Z, got %r" % s)
    n = math.sqrt(sum(x * x for x in v))
    return [x / n for x in v]


class Parser(argparse.ArgumentParser):
    def error(self, message):
        print("ember_sim: error: %s" % message, file=sys.stderr)
        sys.exit(2)


def parser():
    ap = Parser(prog="ember_sim.py", description=__doc__.split("\n\n")[0],
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--input", required=True, help="fire VDB sequence pattern ($F4, ####, %%04d)")
    ap.add_argument("--output", action="append", required=True,
                    help="cache pattern, .geo or .ply (repeat for both)")
    ap.add_argument("--frames", help="frame list (default: every frame on disk)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--units", choices=["fireflakes", "mantaflow"], default="fireflakes",
                    help="fire velocity: world units/s (fireflakes) or cells per time unit (mantaflow)")
    ap.add_argument("--time-units-per-frame", type=positive("--time-units-per-frame"), default=1.2)
    ap.add_argument("--fps", type=positive("--fps"), default=24.0)
    ap.add_argument("--substeps", type=int, default=3)
    ap.add_argument("--birth-flame", type=nonneg("--birth-flame"), default=0.3,
                    help="flame threshold (grid value)")
    ap.add_argument("--birth-rise", type=finite("--birth-rise"), default=None,
                    help="also require flame_f - flame_{f-1} > this (off by default: see README.md)")
    ap.add_argument("--birth-rate", type=nonneg("--birth-rate"), default=0.15,
                    help="expected births per voxel per frame per unit flame")
    ap.add_argument("--eject", type=nonneg("--eject"), default=0.3,
                    help="ejection kick, world units/s per unit flame")
    ap.add_argument("--temperature-scale", type=finite("--temperature-scale"), default=1.0)
    ap.add_argument("--max-age", type=positive("--max-age"), default=1.0, help="seconds")
    ap.add_argument("--life-spread", type=nonneg("--life-spread"), default=0.4)
    ap.add_argument("--pscale", type=positive("--pscale"), default=0.1, help="radius in voxels")
    ap.add_argument("--tau", type=positive("--tau"), default=0.25, help="velocity relaxation time, s")
    ap.add_argument("--lift", type=finite("--lift"), default=1.2, help="lift at birth, world/s^2")
    ap.add_argument("--lift-decay", type=positive("--lift-decay"), default=0.4, help="s")
    ap.add_argument("--gravity", type=finite("--gravity"), default=0.5, help="world/s^2")
    ap.add_argument("--cool-time", type=positive("--cool-time"), default=0.8, help="s")
    ap.add_argument("--up", type=vec3, default=[0.0, 1.0, 0.0])
    ap.add_argument("--domain-padding", type=nonneg("--domain-padding"), default=4.0, help="voxels")
    ap.add_argument("--no-velocity", action="store_true", help="omit v from the caches")
    ap.add_argument("--id-name", choices=["id", "flake_id"], default="id")
    ap.add_argument("--first-id", type=int, default=0)
    ap.add_argument("--stats", help="write per-frame born/died/alive/mean speed as JSON")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv):
    args = parser().parse_args(argv)
    if args.substeps < 1 or args.substeps > 1000:
        print("ember_sim: error: --substeps: must be 1..1000, got %d" % args.substeps, file=sys.stderr)
        return 2
    if args.first_id < 0 or args.first_id > 2**31 - 1:
        print("ember_sim: error: --first-id: must be 0..2^31-1", file=sys.stderr)
        return 2
    h = 1.0 / (args.fps * args.substeps)
    if h >= args.tau or h >= args.cool_time:
        print("ember_sim: error: --substeps %d: the substep %.4g s must be shorter than --tau and "
              "--cool-time (explicit Euler)" % (args.substeps, h), file=sys.stderr)
        return 2
    try:
        stats = run(args)
    except Fail as e:
        print("ember_sim: error: %s" % e, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
