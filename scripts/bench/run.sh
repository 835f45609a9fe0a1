#!/usr/bin/env bash
# Whole-process benchmark, one command:  bash scripts/bench/run.sh [FRAMES] [--rss-check]
# (BENCH_REPEAT=N: interleaved rounds of the timed runs, medians reported; default 3)
#
# Builds release, makes a synthetic 640x480 RGB-D dataset of FRAMES frames (default 100) with
# the fixture generator, and times on the same frames: viewbank generate --threads 1 and with
# all cores (the default threads, and --threads $(nproc)); the NumPy baseline
# (scripts/bench/numpy_baseline.py); the I/O floor (decode the same inputs, write the same
# bytes: examples/io_floor.rs). With --rss-check it also runs 1000 frames
# to compare peak RSS. Then a slow geometry model (fixtures/models/slow_plane.onnx, >= 50 ms a
# frame) to check that decode, splat and write hide behind inference. Runs the criterion kernel
# benches, and writes everything to docs/PERFORMANCE.md with the machine and the command.
set -euo pipefail
# The renderer the whole-process figures use (RENDER=mesh for the mesh; the figures in
# docs/PERFORMANCE.md are the point splat's, the renderer they were first measured with).
RENDER=${RENDER:-points}
cd "$(dirname "$0")/../.."
FRAMES=${1:-100}
RSS_CHECK=0
for a in "$@"; do [ "$a" = --rss-check ] && RSS_CHECK=1; done
REPEAT=${BENCH_REPEAT:-3}
CMD="bash scripts/bench/run.sh $*"
[ -n "${BENCH_REPEAT:-}" ] && CMD="BENCH_REPEAT=$BENCH_REPEAT $CMD"
bash scripts/setup-venv.sh
cargo build --release --locked -p viewbank --examples --bins -q
PY=.venv/bin/python
VB=target/release/viewbank
WORK=target/bench
mkdir -p "$WORK"

dataset() { # N -> path (cached)
  local n=$1 d="$WORK/data-640x480-$1"
  if [ ! -f "$d/frames.jsonl" ]; then
    echo "making $n synthetic 640x480 frames in $d" >&2
    $PY scripts/make_fixtures.py --out "$d" --frames "$n" --episodes $(( (n + 9) / 10 )) --width 640 --height 480 >/dev/null
  fi
  echo "$d"
}
measure() { $PY scripts/bench/measure.py "$@"; }

DS=$(dataset "$FRAMES")
rm -rf "$WORK"/out-* "$WORK"/m-*.json
# Every timed run is repeated in REPEAT rounds (t1, default, --threads nproc, floor, NumPy) and
# reported by its median wall time; the ratios are taken round by round (runs back to back see
# the same machine: on a VM, CPU and disk speeds drift by tens of per cent over minutes).
for r in $(seq 1 "$REPEAT"); do
  echo "generate --threads 1 (run $r/$REPEAT)" >&2
  measure "$VB" generate "$DS" --render "$RENDER" --out "$WORK/out-t1" --threads 1 --quiet --json > "$WORK/m-t1-$r.json"
  rm -rf "$WORK/out-t1"
  echo "generate, default threads (run $r/$REPEAT)" >&2
  measure "$VB" generate "$DS" --render "$RENDER" --out "$WORK/out-tn" --quiet --json > "$WORK/m-tn-$r.json"
  rm -rf "$WORK/out-tn"
  echo "generate --threads $(nproc) (run $r/$REPEAT)" >&2
  measure "$VB" generate "$DS" --render "$RENDER" --out "$WORK/out-tn" --threads "$(nproc)" --quiet --json > "$WORK/m-tall-$r.json"
  BYTES=$($PY -c "import json,sys; print(json.loads(json.load(open(sys.argv[1]))['stdout'])['bytes_written'])" "$WORK/m-tn-$r.json")
  SHARDS=$($PY -c "import json,sys; print(json.loads(json.load(open(sys.argv[1]))['stdout'])['shards_written'])" "$WORK/m-tn-$r.json")
  rm -rf "$WORK/out-tn"
  echo "I/O floor (run $r/$REPEAT)" >&2
  measure target/release/examples/io_floor "$DS" "$WORK/out-floor" "$BYTES" "$SHARDS" > "$WORK/m-floor-$r.json"
  rm -rf "$WORK/out-floor"
  echo "numpy baseline (run $r/$REPEAT)" >&2
  measure "$PY" scripts/bench/numpy_baseline.py "$DS" "$WORK/out-np" > "$WORK/m-np-$r.json"
  rm -rf "$WORK/out-np"
done
RSS1000=""
if [ "$RSS_CHECK" = 1 ]; then
  DS1000=$(dataset 1000)
  echo "generate 1000 frames (RSS check)" >&2
  RSS1000=$(measure "$VB" generate "$DS1000" --render "$RENDER" --out "$WORK/out-1000" --quiet --json)
fi
echo "slow model" >&2
SLOWN=$FRAMES
SLOWDS=$DS
SM=$(measure "$VB" generate "$SLOWDS" --render "$RENDER" --out "$WORK/out-slow" --model fixtures/models/slow_plane.onnx --intra-threads 1 --min-coverage 0 --quiet --json)
echo "criterion kernels" >&2
KERNELS=$(cargo bench -q -p viewbank --bench kernels -- --warm-up-time 1 --measurement-time 4 2>/dev/null | grep -E "^kernels/|time:|thrpt:" | grep -v "%" || true)
rm -rf "$WORK"/out-*

$PY - "$FRAMES" "$WORK" "$SM" "$SLOWN" "$RSS1000" "$KERNELS" "$CMD" "$REPEAT" <<'PYEOF'
import glob, json, os, platform, statistics, subprocess, sys, datetime
frames, work, sm, slown, rss1000, kernels, cmd, repeat = sys.argv[1:]
frames, slown = int(frames), int(slown)
sm = json.loads(sm)
def by_run(name):
    return [json.load(open(f"{work}/m-{name}-{r}.json")) for r in range(1, int(repeat) + 1)]
def runs(name):
    rs = sorted(by_run(name), key=lambda r: r["wall_s"])
    med = rs[(len(rs) - 1) // 2]
    return med, [r["wall_s"] for r in rs]
def paired(a, b):
    """Median and range of a's wall / b's wall, run by run (both ran back to back)."""
    q = sorted(x["wall_s"] / y["wall_s"] for x, y in zip(by_run(a), by_run(b)))
    return statistics.median(q), q
(g1, w1), (gn, wn), (ga, wa), (fl, wfl), (np_, wnp) = runs("t1"), runs("tn"), runs("tall"), runs("floor"), runs("np")
s1, sn, ssm = (json.loads(x["stdout"]) for x in (g1, gn, sm))
sfl = json.loads(fl["stdout"])
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
views = s1["views_written"]
workers = max(os.cpu_count() - 1, 1)
mb = sn["bytes_written"] / 1e6
def row(name, r, wall, walls=None):
    every = ", ".join(f"{w:.2f}" for w in (walls or [wall]))
    return f"| {name} | {frames / wall:.1f} | {views / wall:.0f} | {mb / wall:.1f} | {r['max_rss_mb']:.0f} | {wall:.2f} | {r['cpu_s']:.2f} | {every} |"
lines = [
    "# Performance", "",
    f"Measured {datetime.date.today()} on `{platform.node()}`: {os.cpu_count()} cores (`nproc`), {cpu}.",
    f"Command: `{cmd}` (everything below comes from that one run; numbers vary with other load on the machine).", "",
    f"## Whole process: {frames} synthetic 640×480 RGB-D frames, 10 views each, default flags", "",
    f"Every row is the median of {repeat} interleaved runs (every run's wall time in the last column): one round runs `--threads 1`, the default, `--threads {os.cpu_count()}`, the I/O floor and NumPy back to back, and the ratios below are taken round by round (this VM's CPU and disk speeds drift by tens of per cent over minutes).", "",
    "Besides its worker threads (`--threads`: rendering) a run has a writer thread (hashing and writing), a geometry thread (decoding images; depth files are read on rayon's global pool) and a syncer, so `--threads 1` uses more than one core (CPU s = user + system shows how much). The default, `--threads 0`, is one worker per core less one for the writer at this (full) output size, at least one.", "",
    "| run | frames/s | views/s | MB/s written | peak RSS (MB) | wall (s) | CPU (s) | every run's wall (s) |", "|---|---|---|---|---|---|---|---|",
    row("viewbank generate --threads 1", g1, g1["wall_s"], w1),
    row(f"viewbank generate, default threads (all {os.cpu_count()} cores: {workers} worker{'s' if workers > 1 else ''} + writer)", gn, gn["wall_s"], wn),
    row(f"viewbank generate --threads {os.cpu_count()}", ga, ga["wall_s"], wa),
    row("NumPy baseline (scripts/bench/numpy_baseline.py)", np_, np_["wall_s"], wnp),
    row("I/O floor (examples/io_floor.rs: decode + write the same bytes)", fl, fl["wall_s"], wfl), "",
]
r_np, q_np = paired("np", "t1")
r_floor, q_floor = paired("tn", "floor")
each = lambda q, f: ", ".join(f.format(x) for x in q)
lines += [f"- viewbank/NumPy speed-up (`--threads 1` vs NumPy, same frames): **{r_np:.1f}×** median of the rounds ({each(q_np, '{:.1f}')}) (target ≥ 30×: {'met' if r_np >= 30 else 'NOT met'}).",
          f"- viewbank (all cores, default threads) / I/O floor wall time: **{r_floor:.2f}×** median of the rounds ({each(q_floor, '{:.2f}')}) (target ≤ 1.3×, issue #12: {'met' if r_floor <= 1.3 else 'NOT met'}); the median floor run = decode {sfl['decode_s']:.2f} s + write {sfl['write_s']:.2f} s."]
if rss1000:
    r = json.loads(rss1000)
    d = abs(r["max_rss_mb"] - gn["max_rss_mb"]) / gn["max_rss_mb"]
    lines.append(f"- Peak RSS, {frames} vs 1000 frames (all cores): {gn['max_rss_mb']:.0f} MB vs {r['max_rss_mb']:.0f} MB, differ by {100 * d:.1f} % (target < 10 %: {'met' if d < 0.10 else 'NOT met'}).")
else:
    lines.append("- Peak RSS 100 vs 1000 frames: not run (pass `--rss-check`).")
ratio = sm["wall_s"] / max(ssm["geometry_s"], 1e-9)
per = ssm["geometry_s"] / slown * 1000
lines += [f"- Slow geometry model (`slow_plane.onnx`, `--intra-threads 1`, {slown} frames): model stage {ssm['geometry_s']:.2f} s ({per:.0f} ms a frame), wall {sm['wall_s']:.2f} s: **{ratio:.2f}×** the model's own time (target ≤ 1.15×: {'met' if ratio <= 1.15 else 'NOT met'}).", "",
          "## Kernels (criterion, `cargo bench -p viewbank --bench kernels`)", "",
          "Elements are points (or point-views for the 10-view splat, pixels for coverage and resize, bytes for the shard encode); ns per point = time / elements.", "", "```text", kernels, "```", ""]
text = "\n".join(lines)
# Keep hand-written sections (after the marker) across reruns.
path = "docs/PERFORMANCE.md"
keep = ""
if os.path.exists(path):
    old = open(path).read()
    if "<!-- notes -->" in old:
        keep = old[old.index("<!-- notes -->"):]
open(path, "w").write(text + "\n" + (keep or "<!-- notes -->\n"))
print(text)
PYEOF
