#!/usr/bin/env python3
"""Prototype of the job template `fireflakes farm openjd` should write (prep for issue 13).

Writes an Open Job Description 2023-09 job template (YAML; no extensions) for a chunked
`fireflakes run`. Used to try the design with the real `openjd check` / `openjd run`
before it is written in Rust; see /work/notes/farm.md for the reasoning.

Shape:
  [Calibrate] -> "Flakes chunk 1/N" -> ... -> "Flakes chunk N-1/N" -> "Flakes" (chunk N/N)
Each chunk is its own step and depends on the previous one (OpenJD orders only steps, never
the tasks inside one step). With --wedge, every chunk step has one task per wedge value
(task parameter `Wedge`), so the wedges run in parallel on a farm, each into its own folder.

Usage:
  proto_openjd.py --chunks 3 [--calibrate] [--wedge amount=0.05,0.1,0.2] [--frames-mode chunk|literal]
                  [--literal-frames 1-6,7-11,12-16] > job.yaml

--frames-mode chunk   : each chunk passes `--frames {{Param.Frames}} --chunk K/N` (fireflakes splits
                        the edited frame list; Frames stays editable at submission) [proposed flag]
--frames-mode literal : each chunk passes its own literal frame range (works with today's CLI;
                        the frame list is then fixed when the template is generated)
Extra tokens after `--` are passed to every chunk unchanged (e.g. -- --velocity-unit ...).
"""
import argparse
import json
import sys


def q(s: str) -> str:
    """YAML scalar: JSON strings are valid YAML 1.2 double-quoted scalars."""
    return json.dumps(s)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--chunks", type=int, required=True)
    ap.add_argument("--calibrate", action="store_true")
    ap.add_argument("--wedge", default=None, help="amount=V1,V2,... or seed=S1,S2,...")
    ap.add_argument("--frames-mode", choices=["chunk", "literal"], default="chunk")
    ap.add_argument("--literal-frames", default=None)
    ap.add_argument("--default-frames", default="1-16")
    ap.add_argument("--default-amount", default="0.08")
    ap.add_argument("--name", default="fireflakes flakes")
    ap.add_argument("extra", nargs="*")
    a = ap.parse_args()
    n = a.chunks
    if n < 1:
        print("--chunks must be >= 1", file=sys.stderr)
        return 2
    literal = a.literal_frames.split(",") if a.literal_frames else None
    if a.frames_mode == "literal" and (not literal or len(literal) != n):
        print("--literal-frames needs exactly --chunks ranges", file=sys.stderr)
        return 2
    if a.calibrate and a.wedge:
        print("--calibrate with --wedge is not prototyped (calibrate per wedge chain)", file=sys.stderr)
        return 2
    for tok in a.extra:
        if "{{" in tok or "}}" in tok:
            print(f"argument {tok!r} contains '{{{{' or '}}}}', which a job template cannot carry", file=sys.stderr)
            return 2
    wedge_key, wedge_vals = None, []
    if a.wedge:
        wedge_key, _, vals = a.wedge.partition("=")
        wedge_vals = [v for v in vals.split(",") if v]
        if wedge_key not in ("amount", "seed") or not wedge_vals:
            print("--wedge must be amount=V1,V2,... or seed=S1,S2,...", file=sys.stderr)
            return 2

    L = []
    w = L.append
    w("specificationVersion: jobtemplate-2023-09")
    w(f"name: {q(a.name)}")
    w("description: " + q("Chunked fireflakes run. Chunk k resumes from the checkpoint chunk k-1 wrote, so the "
                          "chunks are steps chained by dependencies (tasks of one step have no order)."))
    w("parameterDefinitions:")
    w("  - name: Fireflakes")
    w("    type: STRING")
    w("    description: fireflakes executable on the workers (name on PATH or absolute path)")
    w("    default: fireflakes")
    w("  - name: InputPattern")
    w("    type: PATH")
    w("    objectType: FILE")
    w("    dataFlow: IN")
    w("    description: " + q("Fire VDB sequence, frame pattern $F4, ####, %04d (absolute)"))
    if wedge_key:
        w("  - name: OutputDir")
        w("    type: PATH")
        w("    objectType: DIRECTORY")
        w("    dataFlow: OUT")
        w("    description: one sub-folder per wedge is made here")
        w("  - name: OutputName")
        w("    type: STRING")
        w("    description: cache file name pattern inside each wedge folder")
        w("    default: " + q("fl.$F4.bgeo"))
    else:
        w("  - name: OutputPattern")
        w("    type: PATH")
        w("    objectType: FILE")
        w("    dataFlow: OUT")
        w("    description: " + q("cache pattern, e.g. /shots/x/flakes/fl.$F4.bgeo"))
    w("  - name: CheckpointDir")
    w("    type: PATH")
    w("    objectType: DIRECTORY")
    w("    dataFlow: INOUT")
    w("    description: shared folder for the chunk-to-chunk checkpoint (must be visible to every worker)")
    w("  - name: Frames")
    w("    type: STRING")
    w("    description: " + q("frames, fireflakes syntax: 1-100, 1-100x2, 1,5,9"))
    w(f"    default: {q(a.default_frames)}")
    if wedge_key != "amount":
        if a.calibrate:
            w("  - name: TargetCount")
            w("    type: INT")
            w("    description: births over the whole frame range; Calibrate finds the --amount")
            w("    default: 2000")
            w("    minValue: 1")
        else:
            w("  - name: Amount")
            w("    type: FLOAT")
            w("    description: birth threshold (--amount)")
            w(f"    default: {a.default_amount}")
            w("    minValue: 0")
    if wedge_key != "seed":
        w("  - name: Seed")
        w("    type: INT")
        w("    default: 0")
        w("    minValue: 0")

    if wedge_key:
        sub = "amount-{{Task.Param.Wedge}}" if wedge_key == "amount" else "seed-{{Task.Param.Wedge}}"
        out = "{{Param.OutputDir}}/" + sub + "/{{Param.OutputName}}"
        ck = "{{Param.CheckpointDir}}/" + sub
    else:
        out = "{{Param.OutputPattern}}"
        ck = "{{Param.CheckpointDir}}"

    w("steps:")
    prev = None
    if a.calibrate:
        w("  - name: Calibrate")
        w("    description: find the --amount that gives TargetCount births over Frames")
        w("    script:")
        w("      actions:")
        w("        onRun:")
        w("          command: " + q("{{Param.Fireflakes}}"))
        args = ["calibrate", "--input", "{{Param.InputPattern}}", "--frames", "{{Param.Frames}}",
                "--target-count", "{{Param.TargetCount}}", "--seed", "{{Param.Seed}}",
                "--json-out", "{{Param.CheckpointDir}}/calibration.json"] + a.extra
        w("          args: [" + ", ".join(q(x) for x in args) + "]")
        prev = "Calibrate"
    for k in range(1, n + 1):
        name = "Flakes" if k == n else f"Flakes chunk {k}/{n}"
        w(f"  - name: {q(name)}")
        w(f"    description: {q(f'chunk {k} of {n}')}")
        if prev:
            w("    dependencies:")
            w(f"      - dependsOn: {q(prev)}")
        if wedge_key:
            w("    parameterSpace:")
            w("      taskParameterDefinitions:")
            w("        - name: Wedge")
            w("          type: " + ("STRING" if wedge_key == "amount" else "INT"))
            w("          range: [" + ", ".join(q(v) if wedge_key == "amount" else v for v in wedge_vals) + "]")
        w("    script:")
        w("      actions:")
        w("        onRun:")
        w("          command: " + q("{{Param.Fireflakes}}"))
        args = ["run", "--input", "{{Param.InputPattern}}", "--output", out, "--checkpoint", ck]
        if a.frames_mode == "chunk":
            args += ["--frames", "{{Param.Frames}}", "--chunk", f"{k}/{n}"]
        else:
            args += ["--frames", literal[k - 1]]
        if k > 1:
            args += ["--resume"]
        if wedge_key == "amount":
            args += ["--amount", "{{Task.Param.Wedge}}"]
        elif a.calibrate:
            args += ["--amount-from", "{{Param.CheckpointDir}}/calibration.json"]
        else:
            args += ["--amount", "{{Param.Amount}}"]
        args += ["--seed", "{{Task.Param.Wedge}}" if wedge_key == "seed" else "{{Param.Seed}}"]
        args += a.extra
        w("          args: [" + ", ".join(q(x) for x in args) + "]")
        prev = name
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
