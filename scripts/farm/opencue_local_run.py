#!/usr/bin/env python3
"""Run an OpenCue job spec (cjsl XML) on this machine the way a farm would, serially.

Not OpenCue: a small stand-in so a test can execute a generated spec without a Cuebot/RQD.
What it copies from OpenCue's documented behaviour:
  * each layer's frames come from <range> split into tasks of <chunk> frames;
  * Cuebot replaces #FRAME_START# #FRAME_END# #IFRAME# #ZFRAME# #FRAME_CHUNK# #LAYER#
    #JOB# #FRAMESPEC# in <cmd> per task;
  * RQD writes the command text to a file and a POSIX shell runs it (so quoting matters);
  * LAYER_ON_LAYER depends run a layer only after every task of the layer it depends on.
Layers run in dependency order (ties: document order); any other depend type is refused.
Exit status: 0 all tasks ok, the failing task's status otherwise, 2 bad spec.

Usage: opencue_local_run.py SPEC.xml [--dry-run]
"""
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET


def frames_of(rng: str) -> list[int]:
    out: list[int] = []
    for part in rng.split(","):
        part = part.strip()
        step = 1
        if "x" in part:
            part, s = part.split("x", 1)
            step = int(s)
        if "-" in part[1:]:
            i = part.index("-", 1)
            a, b = int(part[:i]), int(part[i + 1:])
            out.extend(range(a, b + 1, step))
        else:
            out.append(int(part))
    return out


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    dry = "--dry-run" in sys.argv[2:]
    root = ET.parse(sys.argv[1]).getroot()
    job = root.find("job")
    if job is None:
        print("spec has no <job>", file=sys.stderr)
        return 2
    job_name = job.get("name")
    layers = {}
    order = []
    for layer in job.find("layers"):
        name = layer.get("name")
        layers[name] = layer
        order.append(name)
    deps: dict[str, set[str]] = {n: set() for n in order}
    dep_root = root.find("depends")
    for d in (dep_root if dep_root is not None else []):
        if d.get("type") != "LAYER_ON_LAYER":
            print(f"depend type {d.get('type')} is not supported here", file=sys.stderr)
            return 2
        er, on = d.findtext("deplayer"), d.findtext("onlayer")
        if er not in deps or on not in deps:
            print(f"depend names an unknown layer: {er} on {on}", file=sys.stderr)
            return 2
        deps[er].add(on)
    done: set[str] = set()
    while len(done) < len(order):
        ready = [n for n in order if n not in done and deps[n] <= done]
        if not ready:
            print("dependency cycle", file=sys.stderr)
            return 2
        name = ready[0]
        layer = layers[name]
        cmd = layer.findtext("cmd")
        fr = frames_of(layer.findtext("range"))
        chunk = int(layer.findtext("chunk"))
        for i in range(0, len(fr), chunk):
            task = fr[i:i + chunk]
            s, e = task[0], task[-1]
            text = cmd
            for tok, val in (("#ZFRAME#", "%04d" % s), ("#IFRAME#", str(s)),
                             ("#FRAME_START#", str(s)), ("#FRAME_END#", str(e)),
                             ("#FRAME_CHUNK#", str(chunk)), ("#LAYER#", name),
                             ("#JOB#", job_name), ("#FRAMESPEC#", "%d-%d" % (s, e)),
                             ("#FRAME#", "%04d-%s" % (s, name))):
                text = text.replace(tok, val)
            print(f"[{name} {s}-{e}] {text}", flush=True)
            if dry:
                continue
            with tempfile.NamedTemporaryFile("w", delete=False, prefix="cue-cmd-") as f:
                f.write(text)
            try:
                os.chmod(f.name, 0o755)
                rc = subprocess.call(["/bin/sh", f.name])
            finally:
                os.unlink(f.name)
            if rc != 0:
                print(f"task {name} {s}-{e} failed with status {rc}", file=sys.stderr)
                return rc
        done.add(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
