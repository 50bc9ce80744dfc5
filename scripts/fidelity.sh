#!/usr/bin/env bash
# Reproduce docs/fidelity.md: neural vs physics on the held-out scenes and on the mantaflow plume,
# with the neural run calibrated (--target-count) to the physics birth count.
# Usage: scripts/fidelity.sh [OUT_DIR] [RES] [FRAMES]   (run from the repository root)
# MODEL=FILE runs the neural method with --model FILE instead of the built-in model.
# Both runs use --preset paper (the published methods; docs/fidelity.md's main table) unless
# PRESET=ember (the run default: ash flakes and all, docs/fidelity.md "Under the ember preset").
# KERNEL=K passes --kernel K to the neural run (default: auto, the shipped path; f32 is portable).
# NEURAL=NAME writes the neural run to OUT/<input>/NAME instead of OUT/<input>/neural, and
# REUSE_PHYSICS=1 keeps a finished physics run of an earlier call with the same OUT (its
# stats.json exists), so several models or kernels are compared against one physics run
# (docs/fidelity.md, "Wave 9"). The physics run does not depend on MODEL or KERNEL.
set -euo pipefail
OUT="${1:-fidelity}"
RES="${2:-65x130x130}"
FRAMES="${3:-60}"
# paths relative to the repository (the script may run from any directory)
ROOT=$(cd "$(dirname "$0")/.." && pwd)
FF="${FIREFLAKES:-$ROOT/target/release/fireflakes}"
PRESET="${PRESET:-paper}"
SUFFIX=""; [ "$PRESET" = paper ] || SUFFIX="-$PRESET"   # OUT/fireball-ember/… next to OUT/fireball/…
[ -x "$FF" ] || cargo build --release
mkdir -p "$OUT"

births() { python3 -c "import json,sys; print(sum(f['born'] for f in json.load(open(sys.argv[1]))['frames']))" "$1"; }

pair() { # name input-pattern extra-run-flags...
    local name="$1$SUFFIX" input="$2"; shift 2
    local nn="${NEURAL:-neural}" tail=""; [ "$nn" = neural ] || tail="-$nn"
    if [ -z "${REUSE_PHYSICS:-}" ] || [ ! -f "$OUT/$name/physics/stats.json" ]; then
        rm -f "$OUT/$name/physics/stats.json"   # written last: a run cut short is never reused
        "$FF" --progress none run --method physics --preset "$PRESET" --input "$input" --output "$OUT/$name/physics/fl.\$F4.bgeo" \
            --stats "$OUT/$name/physics/stats.json" "$@"
    fi
    local n; n=$(births "$OUT/$name/physics/stats.json")
    "$FF" --progress none run --method neural --preset "$PRESET" ${MODEL:+--model "$MODEL"} ${KERNEL:+--kernel "$KERNEL"} \
        --input "$input" --output "$OUT/$name/$nn/fl.\$F4.bgeo" --target-count "$n" --stats "$OUT/$name/$nn/stats.json" "$@"
    "$FF" --progress none compare "$OUT/$name/physics/fl.\$F4.bgeo" "$OUT/$name/$nn/fl.\$F4.bgeo" \
        --labels physics,neural --json --plot "$OUT/$name/compare$tail.png" > "$OUT/$name/compare$tail.json"
    python3 - "$OUT/$name/compare$tail.json" "$name${tail}" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))["summary"]
print(f"{sys.argv[2]}: frames {s['frames']}, born {s['total_born_a']} / {s['total_born_b']}, "
      f"median rel. error born {s['born_median_rel_error']:.3f}, alive {s['alive_median_rel_error']:.3f}, "
      f"mean speed {s['mean_speed_median_rel_error']:.3f}, occupancy overlap {s['occupancy_overlap_median']:.3f}, "
      f"W1 position {s['w1_position_median']:.4f}, W1 speed {s['w1_speed_median']:.3f}")
PY
}

for scene in fireball running; do
    # the scene is kept between calls with the same OUT, RES and FRAMES (e.g. PRESET=ember after paper)
    if [ "$(cat "$OUT/$scene/fire/made-with" 2>/dev/null)" != "$RES $FRAMES" ]; then
        rm -f "$OUT/$scene/fire/made-with"
        "$FF" --progress none scene "$scene" --res "$RES" --frames "$FRAMES" --output "$OUT/$scene/fire/fire.\$F4.vdb"
        echo "$RES $FRAMES" > "$OUT/$scene/fire/made-with"
        rm -f "$OUT/$scene/physics/stats.json" "$OUT/$scene"-*/physics/stats.json   # a new scene: no reuse
    fi
    pair "$scene" "$OUT/$scene/fire/fire.\$F4.vdb"
done
pair mantaflow "$ROOT/../shared/fixtures/mantaflow-plume/fire_####.vdb" \
    --velocity-unit voxels-per-time-unit --time-units-per-frame 1.2 --temperature-scale 1.4 --domain-padding 8
