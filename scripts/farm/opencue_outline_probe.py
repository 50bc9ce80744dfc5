#!/usr/bin/env python3
"""Serialize an OpenCue job spec with PyPI opencue-pyoutline, offline (no Cuebot).

Prep for issue 13 (`fireflakes farm opencue`): builds the outline that a chunked fireflakes
run needs -- optional `calibrate` layer, then one single-task layer per chunk, each
LAYER_ON_LAYER-dependent on the previous one, the last named `flakes` -- and prints the XML
pyoutline's cue backend generates for it. Our own generator's XML can then be compared with
this reference structurally (see /work/notes/farm.md).

Usage: opencue_outline_probe.py [--chunks 1-6,7-11,12-16] [--calibrate] [--wedge 0.05,0.1]
                                [--amount A] [--uid N] [-- RUN-ARGS...]
Writes the XML to stdout. Needs: pip install opencue-pyoutline packaging
Session files pyoutline writes during setup go under $HOME/.opencue/sessions: run with HOME
pointing at a scratch folder.
"""
import argparse
import shlex
import sys


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--chunks", default="1-6,7-11,12-16")
    ap.add_argument("--calibrate", action="store_true")
    ap.add_argument("--wedge", default=None, help="comma-separated --amount values")
    ap.add_argument("--fireflakes", default="fireflakes")
    ap.add_argument("--input", default="/shots/a/fire/fire.$F4.vdb")
    ap.add_argument("--output", default="/shots/a/flakes/fl.$F4.bgeo")
    ap.add_argument("--checkpoint", default="/shots/a/flakes/ck")
    ap.add_argument("--amount", default=None, help="fixed --amount for every chunk (no wedge)")
    ap.add_argument("--uid", type=int, default=None, help="uid to write (pyoutline uses the process uid)")
    ap.add_argument("extra", nargs="*", help="after --: arguments passed to every run chunk")
    a = ap.parse_args()

    import outline
    import outline.cuerun
    import outline.depend
    import outline.modules.shell

    chunks = [c.split("-") for c in a.chunks.split(",")]
    first, last = chunks[0][0], chunks[-1][1]
    ol = outline.Outline("fireflakes_flakes", shot="shot010", show="testing", user="artist")

    def cmd(argv):
        # RQD writes <cmd> into a file that a shell runs: quote every argument so $F4
        # and #### reach fireflakes unexpanded.
        return " ".join(shlex.quote(x) for x in argv)

    wedges = a.wedge.split(",") if a.wedge else [None]
    for w in wedges:
        suffix = "" if w is None else "_a" + w.replace(".", "p")
        out = a.output if w is None else a.output.replace("/fl.", "/amount-%s/fl." % w)
        ck = a.checkpoint if w is None else "%s/amount-%s" % (a.checkpoint, w)
        prev = None
        if a.calibrate:
            cal = outline.modules.shell.Shell(
                "calibrate" + suffix,
                command=cmd([a.fireflakes, "calibrate", "--input", a.input, "--frames",
                             "%s-%s" % (first, last), "--target-count", "2000",
                             "--json-out", ck + "/calibration.json"]),
                range="%s-%s" % (first, last), chunk=int(last) - int(first) + 1)
            ol.add_layer(cal)
            prev = cal
        for k, (s, e) in enumerate(chunks, 1):
            name = ("flakes" if k == len(chunks) else "flakes_c%02d" % k) + suffix
            argv = [a.fireflakes, "run", "--input", a.input, "--output", out, "--checkpoint", ck,
                    "--frames", "#FRAME_START#-#FRAME_END#"]
            if k > 1:
                argv.append("--resume")
            if w is not None:
                argv += ["--amount", w]
            elif a.amount is not None:
                argv += ["--amount", a.amount]
            argv += a.extra
            layer = outline.modules.shell.Shell(
                name, command=cmd(argv), range="%s-%s" % (s, e), chunk=int(e) - int(s) + 1)
            ol.add_layer(layer)
            if prev is not None:
                layer.depend_on(prev, outline.depend.DependType.LayerOnLayer)
            prev = layer

    if a.uid is not None:
        import outline.util
        outline.util.get_uid = lambda: a.uid
    launcher = outline.cuerun.OutlineLauncher(ol)
    sys.stdout.write(launcher.serialize(use_pycuerun=False))
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
