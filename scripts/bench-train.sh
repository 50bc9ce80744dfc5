#!/usr/bin/env bash
# Training throughput from caches next to today's (the internal physics recording), side by side in
# one run, repeated (medians):
#   scripts/bench-train.sh [RES] [FRAMES] [SCENE] [REPEATS] [OUT_DIR]     (defaults 33x65x65 24 hellfire 3)
# Both learn the same scene: `train --input fire` (today: the physics method recorded while it runs,
# birth chance 1) and `train --fire fire --flakes caches` (caches written by `run --method physics
# --preset paper --birth-chance 1`, read back: the paper's flakes, as the recording records them).
# Per command: dataset building (samples/s = generator + modifier samples, training and
# validation, over the dataset wall time: the recording's includes the physics simulation, the
# caches' the fire + cache reads) and training (samples/s per epoch, each network).
set -euo pipefail
RES="${1:-33x65x65}"; N="${2:-24}"; SCENE="${3:-hellfire}"; R="${4:-3}"
OUT="${5:-${TMPDIR:-/tmp}/fireflakes-bench-train}"
FF="${FIREFLAKES:-target/release/fireflakes}"
[ -x "$FF" ] || { echo "bench-train: $FF missing: cargo build --release (or set FIREFLAKES)" >&2; exit 2; }
command -v python3 >/dev/null || { echo "bench-train: python3 missing" >&2; exit 2; }
mkdir -p "$OUT"
"$FF" --progress none scene "$SCENE" --res "$RES" --frames "$N" --output "$OUT/fire.\$F4.vdb" >/dev/null
"$FF" --progress none run --method physics --preset paper --birth-chance 1 --input "$OUT/fire.\$F4.vdb" \
    --output "$OUT/ph.\$F4.bgeo" >/dev/null 2>&1
E=(--generator-epochs 20 --modifier-epochs 10 --seed 0)
for i in $(seq "$R"); do
    "$FF" --progress none train --input "$OUT/fire.\$F4.vdb" "${E[@]}" --output "$OUT/internal-$i.safetensors" >/dev/null 2>&1
    "$FF" --progress none train --fire "$OUT/fire.\$F4.vdb" --flakes "$OUT/ph.\$F4.bgeo" "${E[@]}" \
        --holdout-frames 0.2 --output "$OUT/caches-$i.safetensors" >/dev/null 2>&1
done
python3 - "$OUT" "$R" "$FF" <<'PY'
import json, statistics, struct, sys
out, r, ff = sys.argv[1], int(sys.argv[2]), sys.argv[3]
def meta(p):  # the safetensors header's metadata, every value JSON text
    b = open(p, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    return {k: json.loads(v) for k, v in json.loads(b[8:8 + n])["__metadata__"].items()}
rows = {}
for kind in ("internal", "caches"):
    for i in range(1, r + 1):
        m = meta(f"{out}/{kind}-{i}.safetensors")
        t, sc = m["training"], m["sample_counts"]
        # the recording's "total" includes its validation split; the caches' "total" is the
        # training set (validation = the held-out frames, built as well)
        built = lambda g: g["total"] + (g["validation"] if g["train"] == g["total"] else 0)
        samples = built(sc["generator"]) + built(sc["modifier"])
        rows.setdefault(kind, []).append((samples, t["dataset_seconds"], samples / t["dataset_seconds"],
                                          t["generator_samples_per_second"], t["modifier_samples_per_second"]))
print(f"{'source':10} {'samples':>9} {'dataset s':>10} {'dataset samples/s':>18} {'generator train samples/s':>26} {'modifier train samples/s':>25}")
for kind, v in rows.items():
    med = [statistics.median(x[c] for x in v) for c in range(5)]
    print(f"{kind:10} {med[0]:9.0f} {med[1]:10.2f} {med[2]:18.0f} {med[3]:26.0f} {med[4]:25.0f}")
print(f"(medians of {r} runs each, interleaved)")
PY
