#!/usr/bin/env bash
# Creates the project's Python environment in .venv (idempotent).
# It holds what the tests, fixture generators and benchmarks need:
# numpy, Pillow, safetensors (reading banks from Python), onnx (building test
# models) and the onnxruntime wheel whose libonnxruntime.so the CLI loads.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.viewbank-reqs
reqs="numpy==2.4.6 pillow==13.0.0 safetensors==0.8.0 onnx==1.23.2 onnxruntime==1.31.1"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$reqs" ]; then
  .venv/bin/python -m pip install --disable-pip-version-check -q $reqs
  echo "$reqs" > "$stamp"
fi
