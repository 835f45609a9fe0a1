#!/usr/bin/env bash
# Makes docs/img/edge_rtol.png: the same perturbed view of fixture frame ep0/000 rendered from a
# MoGe-like depth map (the true depth blurred 5x5, which creates "flying pixels" between the blocks
# and the table, as monocular models do at discontinuities), without and with --edge-rtol 0.05.
set -euo pipefail
cd "$(dirname "$0")/../.."
bash scripts/setup-venv.sh
cargo build --release --locked -p viewbank -q
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
PY=.venv/bin/python
$PY - "$tmp" <<'PYEOF'
import sys, numpy as np
from PIL import Image
d = np.asarray(Image.open("fixtures/tabletop/depth/ep0_000.png"), dtype=np.float64) * 0.001
p = np.pad(d, 2, mode="edge")
blur = sum(p[i:i + d.shape[0], j:j + d.shape[1]] for i in range(5) for j in range(5)) / 25.0
np.save(f"{sys.argv[1]}/blur.npy", blur.astype(np.float32))
PYEOF
$PY scripts/onnx/make_test_models.py --bake-depth "$tmp/blur.npy" --K 90,90,47.5,35.5 \
  --shift0 0.4 --scale0 1.3 --out "$tmp/blur.onnx" >/dev/null
mkdir -p "$tmp/ds"; cp -r fixtures/tabletop/. "$tmp/ds/"
head -n 1 fixtures/tabletop/frames.jsonl > "$tmp/ds/frames.jsonl"
common=(--model "$tmp/blur.onnx" --views 1 --min-coverage 0 --min-translation 0.15 --max-translation 0.15 --min-rotation 8 --seed 3 -q)
target/release/viewbank generate "$tmp/ds" --out "$tmp/off" "${common[@]}"
target/release/viewbank generate "$tmp/ds" --out "$tmp/on" --edge-rtol 0.05 "${common[@]}"
$PY - "$tmp" <<'PYEOF'
import sys, numpy as np
from PIL import Image
from safetensors.numpy import load_file
t = sys.argv[1]
off = load_file(f"{t}/off/shard-00000.safetensors"); on = load_file(f"{t}/on/shard-00000.safetensors")
gap = np.full((72, 4, 3), 255, np.uint8)
row = np.concatenate([off["source_image"][0], gap, off["views"][0, 0], gap, on["views"][0, 0]], axis=1)
Image.fromarray(row).resize((row.shape[1] * 4, row.shape[0] * 4), Image.NEAREST).save("docs/img/edge_rtol.png")
print("coverage without / with filter:", off["coverage"][0, 0], on["coverage"][0, 0])
PYEOF
