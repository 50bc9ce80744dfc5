#!/usr/bin/env python3
"""Stand-in for the fireflakes binary in farm-template experiments.

Prints its argv as JSON (so a test can see exactly what reached the program:
`$F4`, `####`, quotes, spaces) and, when FARM_PROBE_LOG is set or a
`--probe-log FILE` pair is present, appends one line
"<step-label> <argv[1:] joined by spaces>" to that file so the order in which
a farm runner executed the chunks can be checked afterwards.
"""
import json
import os
import sys

args = sys.argv[1:]
print("ARGV " + json.dumps(args), flush=True)
log = os.environ.get("FARM_PROBE_LOG")
if "--probe-log" in args:
    i = args.index("--probe-log")
    log = args[i + 1]
    args = args[:i] + args[i + 2:]
if log:
    with open(log, "a", encoding="utf-8") as f:
        f.write(" ".join(args) + "\n")
fail_on = os.environ.get("FARM_PROBE_FAIL_ON")
if fail_on and fail_on in args:
    print(f"probe: failing on purpose ({fail_on})", file=sys.stderr)
    sys.exit(3)
