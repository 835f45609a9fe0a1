#!/usr/bin/env bash
# Creates the project's Python environment in .venv (idempotent).
# It holds what the tests, fixture generators and benchmarks need:
# numpy, Pillow, safetensors (reading banks from Python), onnx (building test
# models) and the onnxruntime wheel whose libonnxruntime.so the CLI loads;
# then the Python package of python/ (`viewbank`, with its torch extra), blake3 and
# pytest for its tests.
#
# torch comes from PyPI, whose Linux wheel depends on NVIDIA's CUDA wheels (several GB);
# `pip install torch --no-deps` does not import without them (libcudart), so the full
# install is what works here. It is done once: reruns only reinstall python/ when its
# files change (stamps in .venv).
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
stamp=.venv/.viewbank-py-reqs
reqs="torch==2.15.0 blake3==1.0.11 pytest==9.2.0"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$reqs" ]; then
  .venv/bin/python -m pip install --disable-pip-version-check -q $reqs
  echo "$reqs" > "$stamp"
fi
# The package itself (not editable: the tests exercise what `pip install ./python` installs).
stamp=.venv/.viewbank-py-package
sum=$(find python/pyproject.toml python/README.md python/viewbank -type f ! -path '*/__pycache__/*' \
  | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$sum" ]; then
  .venv/bin/python -m pip install --disable-pip-version-check -q --no-deps --no-build-isolation ./python
  echo "$sum" > "$stamp"
fi
