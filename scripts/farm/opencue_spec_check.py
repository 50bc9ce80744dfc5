#!/usr/bin/env python3
"""Check an OpenCue job spec (cjsl XML) against PyPI opencue-pyoutline's own serializer.

Prep for issue 13: the DTD lives in the OpenCue repository (not on any package registry,
and not ours to commit), so the reference is pyoutline, the official Python client that
writes these specs for Cuebot. This script

 1. reads SPEC.xml (ours), checks its DOCTYPE names the spec version pyoutline writes;
 2. rebuilds the same job with pyoutline -- one Shell layer per <layer> with the same
    name, cmd, range, chunk, service, and each LAYER_ON_LAYER <depend> as depend_on() --
    and serializes it offline (no Cuebot needed);
 3. compares the two element trees in document order: tag, attributes, text. The fields
    pyoutline derives from the machine (<uid>, <email>) are compared only for presence;
 4. applies the rules Cuebot's spec parser enforces after DTD validation (names of 3+
    word characters or dots, unique layer names, no root user/uid 0, at most 1000 layers
    and 100000 frames, depends naming existing layers, no cycles).

Exit 0 when equal and valid, 1 with one line per difference otherwise, 2 on unreadable input.
Needs: pip install opencue-pyoutline packaging (pyoutline 1.37.0 does not declare packaging).
pyoutline writes session files under $HOME/.opencue: run with HOME set to a scratch folder.
"""
import re
import sys
import xml.etree.ElementTree as ET

NAME_RE = re.compile(r"^[\w.]{3,}$")


def fail_lines_semantic(root: ET.Element) -> list[str]:
    errs = []
    user = (root.findtext("user") or "").strip()
    uid = (root.findtext("uid") or "").strip()
    if user == "root" or uid == "0":
        errs.append(f"spec: user {user!r} uid {uid!r}: Cuebot refuses jobs launched as root")
    for tag in ("show", "shot"):
        v = (root.findtext(tag) or "").strip().replace("-", "_").lower()
        if not NAME_RE.match(v):
            errs.append(f"spec/{tag}: {v!r} is not 3+ word characters")
    job = root.find("job")
    if job is None:
        return errs + ["spec: no <job>"]
    layers = job.find("layers")
    names = []
    frames = 0
    for layer in (layers if layers is not None else []):
        n = (layer.get("name") or "").replace("-", "_").lower()
        if not NAME_RE.match(n):
            errs.append(f"layer {n!r}: name is not 3+ word characters or dots")
        if n in names:
            errs.append(f"layer {n!r}: defined twice")
        names.append(n)
        try:
            chunk = int(layer.findtext("chunk"))
            if chunk < 1:
                raise ValueError
        except (TypeError, ValueError):
            errs.append(f"layer {n!r}: <chunk> {layer.findtext('chunk')!r} is not a positive integer")
            chunk = 1
        rng = layer.findtext("range") or ""
        if not re.match(r"^-?\d+(-\-?\d+(x\d+)?)?(,-?\d+(-\-?\d+(x\d+)?)?)*$", rng.strip()):
            errs.append(f"layer {n!r}: <range> {rng!r} is not a frame range")
        else:
            count = 0
            for part in rng.split(","):
                m = re.match(r"^(-?\d+)(?:-(-?\d+)(?:x(\d+))?)?$", part)
                a = int(m.group(1))
                b = int(m.group(2)) if m.group(2) else a
                s = int(m.group(3)) if m.group(3) else 1
                count += len(range(a, b + 1, s))
            frames += -(-count // chunk)
    if not names:
        errs.append("job: no layers")
    if len(names) > 1000:
        errs.append(f"job: {len(names)} layers, Cuebot allows 1000")
    if frames > 100000:
        errs.append(f"job: {frames} tasks, Cuebot allows 100000")
    graph = {n: set() for n in names}
    deps = root.find("depends")
    for d in (deps if deps is not None else []):
        er = (d.findtext("deplayer") or "").replace("-", "_").lower()
        on = (d.findtext("onlayer") or "").replace("-", "_").lower()
        for x in (er, on):
            if x and x not in graph:
                errs.append(f"depend: layer {x!r} does not exist")
        if er in graph and on in graph:
            graph[er].add(on)
    state: dict[str, int] = {}

    def visit(n: str) -> bool:
        state[n] = 1
        for m in graph[n]:
            if state.get(m) == 1 or (m not in state and not visit(m)):
                return False
        state[n] = 2
        return True

    for n in names:
        if n not in state and not visit(n):
            errs.append(f"depends: cycle through layer {n!r}")
            break
    return errs


def rebuild_with_pyoutline(root: ET.Element) -> str:
    import outline
    import outline.cuerun
    import outline.depend
    import outline.modules.shell

    job = root.find("job")
    ol = outline.Outline(job.get("name"), shot=root.findtext("shot"), show=root.findtext("show"),
                         user=root.findtext("user"))
    by_name = {}
    for layer in job.find("layers"):
        args = dict(command=layer.findtext("cmd"), range=layer.findtext("range"),
                    chunk=int(layer.findtext("chunk")))
        svc = layer.find("services/service")
        if svc is not None and svc.text and svc.text.strip() != "shell":
            args["service"] = svc.text.strip()
        for tag in ("cores", "memory", "tags", "timeout", "timeout_llu"):
            v = layer.findtext(tag)
            if v is not None:
                args[tag] = float(v) if tag == "cores" else v
        lay = outline.modules.shell.Shell(layer.get("name"), **args)
        ol.add_layer(lay)
        by_name[layer.get("name")] = lay
    deps = root.find("depends")
    for d in (deps if deps is not None else []):
        if d.get("type") != "LAYER_ON_LAYER":
            raise ValueError(f"depend type {d.get('type')} not rebuilt by this check")
        by_name[d.findtext("deplayer")].depend_on(by_name[d.findtext("onlayer")],
                                                  outline.depend.DependType.LayerOnLayer)
    launcher = outline.cuerun.OutlineLauncher(
        ol, pause=(root.findtext("job/paused") == "True"),
        priority=int(root.findtext("job/priority") or 1),
        maxretries=root.findtext("job/maxretries") or "2",
        nomail=root.find("email") is None)
    if root.findtext("facility"):
        launcher.set_flag("facility", root.findtext("facility"))
    return launcher.serialize(use_pycuerun=False)


def compare(ours: ET.Element, ref: ET.Element, path: str, out: list[str]) -> None:
    if ours.tag != ref.tag:
        out.append(f"{path}: element <{ours.tag}>, pyoutline writes <{ref.tag}>")
        return
    if ours.attrib != ref.attrib:
        out.append(f"{path}: attributes {ours.attrib}, pyoutline writes {ref.attrib}")
    if ours.tag not in ("uid", "email"):
        a, b = (ours.text or "").strip(), (ref.text or "").strip()
        if a != b:
            out.append(f"{path}: text {a!r}, pyoutline writes {b!r}")
    oc, rc = list(ours), list(ref)
    for i in range(max(len(oc), len(rc))):
        if i >= len(oc):
            out.append(f"{path}: missing <{rc[i].tag}> (child {i + 1}) that pyoutline writes")
            continue
        if i >= len(rc):
            out.append(f"{path}: extra <{oc[i].tag}> (child {i + 1}) that pyoutline does not write")
            continue
        name = oc[i].get("name")
        compare(oc[i], rc[i], f"{path}/{oc[i].tag}" + (f"[{name}]" if name else f"[{i + 1}]"), out)


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    try:
        text = open(sys.argv[1], encoding="utf-8").read()
        ours = ET.fromstring(text)
    except (OSError, ET.ParseError) as e:
        print(f"{sys.argv[1]}: {e}", file=sys.stderr)
        return 2
    import outline
    want = outline.config.get("outline", "spec_version")
    m = re.search(r'<!DOCTYPE spec PUBLIC "SPI Cue  Specification Language" '
                  r'"http://localhost:8080/spcue/dtd/cjsl-([0-9.]+)\.dtd">', text)
    out = []
    if not m:
        out.append("DOCTYPE: missing or not the form pyoutline writes")
    elif m.group(1) != want:
        out.append(f"DOCTYPE: spec version {m.group(1)}, pyoutline writes {want}")
    out += fail_lines_semantic(ours)
    if not out:
        ref = ET.fromstring(rebuild_with_pyoutline(ours))
        compare(ours, ref, "spec", out)
    for line in out:
        print(line)
    if out:
        print(f"{sys.argv[1]}: {len(out)} difference(s) from pyoutline {want}")
        return 1
    print(f"{sys.argv[1]}: same structure as pyoutline's serializer (cjsl-{want}); Cuebot rules hold")
    return 0


if __name__ == "__main__":
    sys.exit(main())
