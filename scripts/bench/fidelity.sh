#!/usr/bin/env bash
# Fidelity benchmark, point splat vs mesh renderer (docs/FIDELITY.md):
#   bash scripts/bench/fidelity.sh [OUT_DIR] [FLAGS...]          (default OUT_DIR: docs/fidelity)
# Builds examples/fidelity.rs (release), ray-casts its analytic scene (a textured table with
# boxes on a floor) at 320x240 for 8 frames, renders 6 perturbed views per frame with
# splat::splat_view and mesh::render_mesh_view at 0.4x, 0.7x, 1x, 1.25x and 2x, compares them
# with ray-cast ground truth, and writes OUT_DIR/fidelity.json, OUT_DIR/table.md and one
# figure per scale (OUT_DIR/scale_<s>.png: source | points | mesh | ground truth | error).
# FLAGS go to the example: --rtol T, --k K (mesh parameters), --frames N, --sweep (a table
# over τ and k instead), --no-figures.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-docs/fidelity}
shift || true
cargo build --release --locked --example fidelity
mkdir -p "$OUT"
target/release/examples/fidelity --out "$OUT" "$@" | tee "$OUT/table.md"
echo
echo "machine: $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores"
