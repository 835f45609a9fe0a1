#!/usr/bin/env bash
# The splat and the mesh against Open3D's project_to_rgbd_image on the same work, in one run:
#   OPEN3D_PY=/path/to/venv/bin/python bash scripts/bench/open3d.sh
# (OPEN3D_PY: a Python with numpy and open3d-cpu from PyPI; default python3.) The work is the
# kernels bench's: 10 views of its 640x480 frame, the point cloud / mesh surface built once.
# viewbank: criterion medians of kernels/{splat,mesh}_10_views_640x480_one_core; Open3D: median of
# 7 rounds of the same 10 views (scripts/bench/open3d_project.py), with its default threads and
# with OMP_NUM_THREADS=1. Prints a markdown table with the machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${OPEN3D_PY:-python3}
BIN=$(cargo bench -q --bench kernels --no-run --message-format=json 2>/dev/null |
  "$PY" -c "import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get('reason') == 'compiler-artifact' and m.get('executable') and m['target']['name'] == 'kernels':
        print(m['executable'])")
CRIT=$("$BIN" --bench 10_views --warm-up-time 1 --measurement-time 5 2>/dev/null | grep -E "^kernels/|time:")
O3D=$(KERNELS_ONCE=views "$BIN" | "$PY" scripts/bench/open3d_project.py 7)
O3D1=$(KERNELS_ONCE=views "$BIN" | OMP_NUM_THREADS=1 "$PY" scripts/bench/open3d_project.py 7)
"$PY" - "$CRIT" "$O3D" "$O3D1" <<'PYEOF'
import json, os, platform, re, sys
crit, o3d, o3d1 = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
unit = {"ns": 1e-6, "µs": 1e-3, "us": 1e-3, "ms": 1.0, "s": 1e3}
med, name = {}, None
for line in crit.splitlines():
    if line.startswith("kernels/"):
        name = line.split()[0].split("/")[1]
    m = re.search(r"time:\s+\[[\d.]+ \S+ ([\d.]+) (\S+)", line)
    if m and name and name not in med:
        med[name] = float(m.group(1)) * unit[m.group(2)]
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
print(f"machine: {platform.node()}, {os.cpu_count()} cores, {cpu}, load average {os.getloadavg()[0]:.1f}")
print(f"open3d {o3d['open3d']}\n")
print("| 10 views of 640x480 | median (ms) | Open3D / this |")
print("|---|---|---|")
ref = o3d["median_ms"]
for k, label in [("splat_10_views_640x480_one_core", "viewbank splat, one core"),
                 ("mesh_10_views_640x480_one_core", "viewbank mesh, one core")]:
    if k in med:
        print(f"| {label} | {med[k]:.1f} | {ref / med[k]:.1f}x |")
print(f"| Open3D project_to_rgbd_image, default threads | {ref:.1f} | 1.0x |")
print(f"| Open3D project_to_rgbd_image, OMP_NUM_THREADS=1 | {o3d1['median_ms']:.1f} | {ref / o3d1['median_ms']:.1f}x |")
PYEOF
