#!/usr/bin/env bash
# Issue 14 goals 2 and 4: `run` (default safe reader) against a bare read of the same frames, with
# wall / CPU / peak RSS and the per-stage sums of `--stats`.
#
#   scripts/run-vs-read.sh [-n FRAMES] [-r REPEATS] [-d DIR] [-k] [-- EXTRA RUN ARGS]
#
# - frames: DIR/fb/fire.$F4.vdb from `fireflakes scene fireball --res 65x130x130 --frames FRAMES`
#   (made once, kept between calls; DIR defaults to /tmp/ff-run-vs-read; -k keeps the caches);
# - per repeat, in this order: the bare reads of the sequence (the vdb_read bench's sequence mode:
#   bare C++, trusted and default `vdb::read_frame`, one pass each), then `run` with the default
#   reader writing .bgeo with `--stats`; every command under `/usr/bin/time -f '%e %U %S %M'`;
# - prints one line per repeat: wall, user+sys CPU (and, with perf, the CPU of the whole process
#   tree incl. the isolated reader process) and peak RSS of `run`, the bare-read walls and
#   the ratios, the largest live count and how many frames had ≥ 500k / ≥ 1M live flakes, and the
#   Σ of read (reader-thread wall), birth, advect, write (writer-thread wall) over the frames and
#   the main thread's wait for reads;
# - FF (default target/release/fireflakes) and BENCH (default: the newest vdb_read bench binary
#   under target/release/deps) can be given in the environment; NICE (default 15) is the nice level;
#   PRESET (default paper, the methods the issue 14 figures measured; ember: run's default);
# - FF2=another/fireflakes: each repeat also runs that binary right after FF (same bare reads,
#   order alternating between repeats), prints its line too and `cmp`s the two runs' caches
#   (an old binary against a new one, side by side in one call);
# - then the steady state: the frames from the first with >= STEADY (default 500000) alive to the
#   last, the run's time for them (from the frames' `done_ms` in --stats) against the bare reads of
#   those frames only (goal 2 asks for the run at >= 500k live, not for an average with the
#   sequence's first frames, which carry few flakes).
#
# - BARE_SETS (default 3): the steady state is also read by bare_cpp, trusted, default_reused and
#   trusted_reused each in processes of its own, BARE_SETS per way, the k-th starting k - 1 frames
#   later; the run is given against the fastest bare_cpp per frame and the default read (as the
#   run reads: default_reused) against the fastest trusted_reused, the trusted read as
#   `run --trust-input` reads (a process reads a whole sequence at one of two speeds, by glibc
#   malloc's state, and ways that share a process share it).
#
# Take only ratios measured in one call on a shared machine; the load average is printed. With the
# kernel's autogroup scheduling (/proc/sys/kernel/sched_autogroup_enabled = 1, Debian's default)
# `nice` does not rank this script against other sessions (each session's group gets an equal
# share); AUTOGROUP=-15 (root) gives this script's group that nice level instead.
#
set -euo pipefail
N=48
R=3
DIR=/tmp/ff-run-vs-read
KEEP=0
while [ $# -gt 0 ]; do
  case "$1" in
    -n) N=$2; shift 2 ;;
    -r) R=$2; shift 2 ;;
    -d) DIR=$2; shift 2 ;;
    -k) KEEP=1; shift ;;
    --) shift; break ;;
    *) echo "usage: $0 [-n FRAMES] [-r REPEATS] [-d DIR] [-k] [-- EXTRA RUN ARGS]" >&2; exit 2 ;;
  esac
done
EXTRA=("$@")
ROOT=$(cd "$(dirname "$0")/.." && pwd)
FF=${FF:-$ROOT/target/release/fireflakes}
# the issue 14 figures are the paper's methods (then the default); PRESET=ember for the run default
PRESET=${PRESET:-paper}
NICE=${NICE:-15}
BARE_SETS=${BARE_SETS:-3}
case "$BARE_SETS" in
  '' | *[!0-9]* | 0) echo "BARE_SETS=$BARE_SETS: give a number of processes, at least 1" >&2; exit 2 ;;
esac
if [ -z "${BENCH:-}" ]; then
  BENCH=$(ls -t "$ROOT"/target/release/deps/vdb_read-* 2>/dev/null | grep -v '\.d$' | head -1 || true)
fi
[ -x "$FF" ] || { echo "no $FF: cargo build --release --bin fireflakes" >&2; exit 2; }
[ -x "${BENCH:-}" ] || { echo "no vdb_read bench binary: cargo bench --bench vdb_read --no-run" >&2; exit 2; }
mkdir -p "$DIR/fb"
last=$(printf '%s/fb/fire.%04d.vdb' "$DIR" "$N")
if [ ! -f "$last" ] || [ "$(ls "$DIR"/fb/*.vdb | wc -l)" -ne "$N" ]; then
  rm -f "$DIR"/fb/*.vdb
  echo "simulating $N frames of fireball 65x130x130 into $DIR/fb ..." >&2
  nice -n "$NICE" "$FF" --progress none scene fireball --res 65x130x130 --frames "$N" \
    --output "$DIR/fb/fire.\$F4.vdb" >&2
fi
if [ -n "${AUTOGROUP:-}" ]; then
  echo "$AUTOGROUP" > /proc/$$/autogroup || { echo "AUTOGROUP=$AUTOGROUP: cannot set /proc/$$/autogroup" >&2; exit 2; }
fi
T=(/usr/bin/time -f '%e %U %S %M')
echo "load before: $(cut -d' ' -f1-3 /proc/loadavg)$( [ -n "${AUTOGROUP:-}" ] && echo " (autogroup nice $AUTOGROUP)"); frames $N; run args: --preset $PRESET ${EXTRA[*]:-}"
for r in $(seq 1 "$R"); do
  out="$DIR/o$r"
  rm -rf "$out"
  mkdir -p "$out"
  bare=$(FF_BENCH_SEQ="$DIR/fb" FF_BENCH_SAMPLES=1 nice -n "$NICE" "$BENCH" --bench 2>&1)
  # the sequence mode's per-case lines: "  NAME  median … ms"
  b_cpp=$(echo "$bare" | awk '$1=="bare_cpp"{print $2}')
  b_tr=$(echo "$bare" | awk '$1=="trusted"{print $2}')
  b_def=$(echo "$bare" | awk '$1=="default"{print $2}')
  b_reu=$(echo "$bare" | awk '$1=="default_reused"{print $2}')
  b_all=$(echo "$bare" | awk '$1=="trusted_all"{print $2}')
  dirs=()
  bins=("$FF")
  [ -n "${FF2:-}" ] && { if [ $((r % 2)) = 1 ]; then bins=("$FF" "$FF2"); else bins=("$FF2" "$FF"); fi; }
  for bin in "${bins[@]}"; do
  o="$out/$(basename "$(dirname "$bin")")-$(echo "$bin" | md5sum | cut -c1-6)"
  mkdir -p "$o"
  dirs+=("$o")
  # CPU of the whole process tree (the isolated reader process included) when perf is there
  PS=()
  command -v perf >/dev/null && PS=(perf stat -x, -e task-clock -o "$o/pstat")
  tm=$( { "${T[@]}" "${PS[@]}" nice -n "$NICE" "$bin" --progress none run --input "$DIR/fb/fire.\$F4.vdb" \
      --frames "1-$N" --output "$o/fl.\$F4.bgeo" --stats "$o/stats.json" --preset "$PRESET" "${EXTRA[@]}" \
      >/dev/null; } 2>&1 | tail -1)
  all=$( [ -f "$o/pstat" ] && grep task-clock "$o/pstat" | cut -d, -f1 || echo nan)
  [ -n "${FF2:-}" ] && echo -n "[$bin] "
  python3 - "$o/stats.json" "$tm" "$b_cpp" "$b_tr" "$b_def" "$r" "$all" "${b_reu:-nan}" "${b_all:-nan}" <<'EOF2'
import json, sys
st = json.load(open(sys.argv[1]))
cpu_all = float(sys.argv[7]) / 1e3
wall, user, sys_, rss = sys.argv[2].split()
wall, cpu = float(wall), float(user) + float(sys_)
b_cpp, b_tr, b_def, b_reu, b_all = (float(x) / 1e3 for x in sys.argv[3:6] + sys.argv[8:10])
fr = st["frames"]
alive = [f["alive"] for f in fr]
s = lambda k: sum(f["times"][k] for f in fr) / 1e3
print(f"repeat {sys.argv[6]}: run wall {wall:.2f} s cpu {cpu:.1f} s (with the reader process {cpu_all:.2f} s) rss {int(rss)/1024:.0f} MB | "
      f"bare_cpp {b_cpp:.2f} s trusted {b_tr:.2f} s default {b_def:.2f} s default_reused {b_reu:.2f} s trusted_all {b_all:.2f} s "
      f"(default/trusted {b_def/b_tr:.3f}) | "
      f"run/bare_cpp {wall/b_cpp:.2f}x run/trusted {wall/b_tr:.2f}x | "
      f"max alive {max(alive)} (>=500k: {sum(a >= 500000 for a in alive)} frames, >=1M: {sum(a >= 1000000 for a in alive)}) | "
      f"sum read {s('read'):.1f} birth {s('birth'):.1f} advect {s('advect'):.1f} write {s('write'):.1f} s")
EOF2
  done
  # the steady state at >= STEADY live flakes (default 500000, goal 2's count): the frames from the
  # first one with that many alive to the last, the run's time for them from the frames' done_ms
  # against the bare reads of the same frames (the bench's sequence mode on links to them)
  first_o=${dirs[0]}
  k0=$(python3 -c 'import json,sys; a=[f["alive"] for f in json.load(open(sys.argv[1]))["frames"]]; print(next((i for i,x in enumerate(a) if x>=int(sys.argv[2])), -1))' "$first_o/stats.json" "${STEADY:-500000}")
  if [ "$k0" -ge 1 ]; then
    tail_dir="$DIR/tail$r"; rm -rf "$tail_dir"; mkdir -p "$tail_dir"
    for f in $(seq $((k0 + 1)) "$N"); do ln -s "$(printf '%s/fb/fire.%04d.vdb' "$DIR" "$f")" "$tail_dir/"; done
    tbare=$(FF_BENCH_SEQ="$tail_dir" FF_BENCH_SAMPLES=1 nice -n "$NICE" "$BENCH" --bench 2>&1)
    t_cpp=$(echo "$tbare" | awk '$1=="bare_cpp"{print $2}')
    t_tr=$(echo "$tbare" | awk '$1=="trusted"{print $2}')
    rm -rf "$tail_dir"
    # every way again in processes of its own: BARE_SETS of them per way, the j-th starting j frames
    # later (j = 0, 1, ...). A process reads a whole sequence at one of two speeds (glibc malloc's
    # state after its first frames decides whether each frame's fresh arrays fault their pages in:
    # 36-40 against 63-71 ms per frame on the same frames; BENCHMARKS.md "Issue 14 wave 22"), and
    # ways sharing a process share that state, so one process may report the slow one. The
    # fastest per frame of each way is what the run (goal 2) and the default read (goal 3) are
    # divided by; `default_reused` and `trusted_reused` are the two reads as the run's reader
    # does them.
    declare -A way_sets=()
    for j in $(seq 0 $((BARE_SETS - 1))); do
      [ $((k0 + 1 + j)) -le "$N" ] || break
      mkdir -p "$tail_dir"
      for f in $(seq $((k0 + 1 + j)) "$N"); do ln -s "$(printf '%s/fb/fire.%04d.vdb' "$DIR" "$f")" "$tail_dir/"; done
      for w in bare_cpp trusted default_reused trusted_reused; do
        ms=$(FF_BENCH_SEQ="$tail_dir" FF_BENCH_SAMPLES=1 FF_BENCH_WAYS=$w nice -n "$NICE" "$BENCH" --bench 2>&1 | awk -v w=$w '$1==w{print $3}')
        [ -n "$ms" ] || { echo "the vdb_read bench printed no $w line (FF_BENCH_WAYS needs this commit's bench: cargo bench --bench vdb_read --no-run)" >&2; exit 2; }
        way_sets[$w]="${way_sets[$w]:-}${way_sets[$w]:+ }$ms"
      done
      rm -rf "$tail_dir"
    done
    sets="${way_sets[bare_cpp]}"
    for i in "${!dirs[@]}"; do
      o=${dirs[$i]}
      [ -n "${FF2:-}" ] && echo -n "[${bins[$i]}] "
      python3 - "$o/stats.json" "$k0" "$t_cpp" "$t_tr" "$N" "$sets" "${way_sets[trusted]}" "${way_sets[default_reused]}" "${way_sets[trusted_reused]}" <<'EOF3'
import json, sys
fr = json.load(open(sys.argv[1]))["frames"]
k0 = int(sys.argv[2]); cpp, tr = float(sys.argv[3]) / 1e3, float(sys.argv[4]) / 1e3
sets = [float(x) for x in sys.argv[6].split()]
tr_sets = [float(x) for x in sys.argv[7].split()]
def_sets = [float(x) for x in sys.argv[8].split()]
trr_sets = [float(x) for x in sys.argv[9].split()]
run = (fr[-1]["done_ms"] - fr[k0 - 1]["done_ms"]) / 1e3
n = len(fr) - k0
print(f"steady state, frames {fr[k0]['frame']}-{fr[-1]['frame']} ({n} frames, {min(f['alive'] for f in fr[k0:])}-{max(f['alive'] for f in fr[k0:])} alive): "
      f"run {run:.2f} s ({1e3 * run / n:.1f} ms/frame) | bare_cpp {cpp:.2f} s trusted {tr:.2f} s | run/bare_cpp {run / cpp:.2f}x run/trusted {run / tr:.2f}x | "
      f"bare_cpp ms/frame from {len(sets)} first frames: {' / '.join(f'{x:.1f}' for x in sets)}; run/fastest {1e3 * run / n / min(sets):.2f}x")
fmt = lambda v: ' / '.join(f'{x:.1f}' for x in v)
print(f"  each way in its own processes, ms/frame from {len(sets)} first frames: bare_cpp {fmt(sets)}, trusted {fmt(tr_sets)}, "
      f"default_reused {fmt(def_sets)}, trusted_reused {fmt(trr_sets)}; fastest default_reused / fastest trusted_reused {min(def_sets) / min(trr_sets):.3f} "
      f"(/ fastest trusted {min(def_sets) / min(tr_sets):.3f})")
EOF3
    done
  fi
  if [ -n "${FF2:-}" ]; then
    d1="$out/$(basename "$(dirname "$FF")")-$(echo "$FF" | md5sum | cut -c1-6)"
    d2="$out/$(basename "$(dirname "$FF2")")-$(echo "$FF2" | md5sum | cut -c1-6)"
    same=0; diff=0
    for c in "$d1"/fl.*.bgeo; do
      if cmp -s "$c" "$d2/$(basename "$c")"; then same=$((same + 1)); else diff=$((diff + 1)); fi
    done
    echo "caches FF vs FF2: $same identical, $diff differ"
  fi
  [ "$KEEP" = 1 ] || rm -rf "$out"
done
echo "load after: $(cut -d' ' -f1-3 /proc/loadavg)"
