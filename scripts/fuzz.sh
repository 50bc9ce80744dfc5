#!/usr/bin/env bash
# A long fuzzing run (docs/reliability.md): the mutation harness of crates/fuzz against a release
# build, N mutants of each of the 13 input kinds, every child under a 2 GiB address-space cap and
# a 20 s wall timeout. Prints the table; reproducers of anything found are in OUT/failures/<id>/
# (repro.sh + files), minimised where possible. A crash found here belongs in fixtures/invalid/
# with a test (tests/integration/reliability.rs).
#
# Usage: scripts/fuzz.sh N [SEED] [OUT]   (from the repository root)
#   N     mutants per kind (CI runs 20 with seed 1; 300 took about 10 minutes on 2 loaded cores)
#   SEED  run seed (default: the date as YYYYMMDD, printed; the same seed gives the same mutants)
#   OUT   output directory (default fuzz-out)
# Extra harness options go in FUZZ_OPTS, e.g. FUZZ_OPTS="--kinds vdb-volume,ply-bin --workers 4".
set -euo pipefail
N="${1:?usage: scripts/fuzz.sh N [SEED] [OUT]}"
SEED="${2:-$(date +%Y%m%d)}"
OUT="${3:-fuzz-out}"
cargo build --release --bin fireflakes --bin fireflakes-fuzz
echo "fuzz: seed $SEED, $N mutants per kind, output in $OUT" >&2
# shellcheck disable=SC2086
exec target/release/fireflakes-fuzz --binary target/release/fireflakes --per-kind "$N" \
    --seed "$SEED" --out "$OUT" ${FUZZ_OPTS:-}
