#!/usr/bin/env bash
# The foreign ember simulator end to end (issue 17 preparation), from the repository root:
#   tests/foreign_sim/run_checks.sh [OUT_DIR]
# 1. foreign caches (.geo + .ply) on the shared mantaflow plume and on the built-in fireball scene;
# 2. every file checked by the independent ../shared/tools/{geo_dump,ply_dump}.py;
# 3. fireflakes' own readers: `compare` .geo vs .ply must agree exactly (born/alive/speed errors 0,
#    overlap 1);
# 4. the tool's neural run (--target-count = the foreign births) and its physics run, both the
#    paper's methods (--preset paper: the foreign sim has no ash), on the
#    same input, each compared with the foreign caches (`compare --json`): the numbers in
#    /work/notes/foreign.md. Exit 1 when a check fails, 2 when a tool is missing.
set -euo pipefail
OUT="${1:-${TMPDIR:-/tmp}/foreign-check}"
FF="${FIREFLAKES:-target/release/fireflakes}"
PY="${FOREIGN_PYTHON:-/usr/bin/python3}"
HERE="$(cd "$(dirname "$0")" && pwd)"
SIM="$HERE/ember_sim.py"
SHARED="${SHARED:-../shared}"
MANTA="$SHARED/fixtures/mantaflow-plume/fire_####.vdb"

[ -x "$FF" ] || { echo "run_checks: $FF missing: build with 'cargo build --release' (or set FIREFLAKES)" >&2; exit 2; }
"$PY" -c "import numpy, pyopenvdb" 2>/dev/null || {
    echo "run_checks: $PY lacks numpy/pyopenvdb (Debian: apt-get install python3-openvdb python3-numpy)" >&2; exit 2; }
[ -f "$SHARED/tools/geo_dump.py" ] || { echo "run_checks: $SHARED/tools/geo_dump.py missing" >&2; exit 2; }

births() { "$PY" -c "import json,sys; d=json.load(open(sys.argv[1])); print(d['total_born'] if 'total_born' in d else sum(f['born'] for f in d['frames']))" "$1"; }

summary() { # compare.json label
    "$PY" - "$1" "$2" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))["summary"]
print(f"{sys.argv[2]}: frames {s['frames']}, born {s['total_born_a']} / {s['total_born_b']}, "
      f"median rel. error born {s['born_median_rel_error']:.3f}, alive {s['alive_median_rel_error']:.3f}, "
      f"mean speed {s['mean_speed_median_rel_error']:.3f}, occupancy overlap {s['occupancy_overlap_median']:.3f}, "
      f"W1 position {s['w1_position_median']:.4f}, W1 speed {s['w1_speed_median']:.3f}")
PY
}

check_files() { # dir frames...
    local dir="$1" bad=0 f
    for f in "$dir"/em.*.geo; do
        "$PY" "$SHARED/tools/geo_dump.py" "$f" >/dev/null || { echo "FAIL geo_dump $f" >&2; bad=1; }
    done
    for f in "$dir"/em.*.ply; do
        "$PY" "$SHARED/tools/ply_dump.py" "$f" >/dev/null || { echo "FAIL ply_dump $f" >&2; bad=1; }
    done
    [ "$bad" = 0 ] || exit 1
    echo "independent checkers: $(ls "$dir"/em.*.geo | wc -l) .geo and $(ls "$dir"/em.*.ply | wc -l) .ply files OK"
}

same_formats() { # dir
    "$FF" --progress none compare "$1/em.\$F4.geo" "$1/em.\$F4.ply" --labels geo,ply --json > "$1/geo-vs-ply.json"
    "$PY" - "$1/geo-vs-ply.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))["summary"]
ok = (s["born_median_rel_error"] == 0 and s["alive_median_rel_error"] == 0
      and s["mean_speed_median_rel_error"] == 0 and s["total_born_a"] == s["total_born_b"]
      and s["occupancy_overlap_median"] == 1)
print("fireflakes readers, .geo vs .ply:", "identical" if ok else "DIFFER", json.dumps(s))
sys.exit(0 if ok else 1)
PY
}

run_case() { # name input unit-flags-for-sim -- unit-flags-for-fireflakes
    local name="$1" input="$2"; shift 2
    local sim=() ff=()
    while [ "$#" -gt 0 ] && [ "$1" != "--" ]; do sim+=("$1"); shift; done
    [ "$#" -gt 0 ] && shift
    ff=("$@")
    local d="$OUT/$name"
    local t0 t1
    t0=$(date +%s.%N)
    "$PY" "$SIM" --input "$input" "${sim[@]}" --quiet --stats "$d/foreign/stats.json" \
        --output "$d/foreign/em.\$F4.geo" --output "$d/foreign/em.\$F4.ply"
    t1=$(date +%s.%N)
    echo "== $name: foreign sim $(births "$d/foreign/stats.json") births in $("$PY" -c "print(round($t1 - $t0, 2))") s"
    check_files "$d/foreign"
    same_formats "$d/foreign"
    local n; n=$(births "$d/foreign/stats.json")
    "$FF" --progress none run --preset paper --input "$input" --output "$d/neural/fl.\$F4.bgeo" --target-count "$n" \
        --stats "$d/neural/stats.json" "${ff[@]}" 2> "$d/neural.log"
    "$FF" --progress none run --method physics --preset paper --input "$input" --output "$d/physics/fl.\$F4.bgeo" \
        --stats "$d/physics/stats.json" "${ff[@]}" 2> "$d/physics.log"
    "$FF" --progress none compare "$d/foreign/em.\$F4.ply" "$d/neural/fl.\$F4.bgeo" --labels foreign,neural \
        --json --plot "$d/foreign-vs-neural.png" > "$d/foreign-vs-neural.json"
    "$FF" --progress none compare "$d/foreign/em.\$F4.ply" "$d/physics/fl.\$F4.bgeo" --labels foreign,physics \
        --json --plot "$d/foreign-vs-physics.png" > "$d/foreign-vs-physics.json"
    summary "$d/foreign-vs-neural.json" "$name foreign vs default neural"
    summary "$d/foreign-vs-physics.json" "$name foreign vs physics (default flags)"
}

mkdir -p "$OUT"
run_case mantaflow "$MANTA" --units mantaflow --time-units-per-frame 1.2 -- \
    --velocity-unit voxels-per-time-unit --time-units-per-frame 1.2 --temperature-scale 1.4 --domain-padding 8
if [ ! -f "$OUT/fireball/fire/fire.0030.vdb" ]; then
    "$FF" --progress none scene fireball --out "$OUT/fireball/fire/fire.\$F4.vdb" --res 33x65x65 --frames 30
fi
run_case fireball "$OUT/fireball/fire/fire.\$F4.vdb" --units fireflakes --
echo "all checks passed"
