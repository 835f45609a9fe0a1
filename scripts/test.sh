#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs what the tests need (Debian's ffmpeg for
# LeRobot videos, scripts/setup-system.sh; the Python
# environment in .venv with numpy, safetensors, onnx, the onnxruntime wheel whose
# libonnxruntime.so the CLI loads, torch, pytest and the python/ package; lerobot 0.4.4 and
# 0.6.1 in their own venvs, scripts/setup-lerobot.sh; tensorflow-cpu and tensorflow-datasets
# in .venv-tfds, scripts/setup-tfds.sh), then runs every
# test of the workspace, then the Python package's tests (python/tests) against the debug
# binaries that cargo test built.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-system.sh
bash scripts/setup-venv.sh
bash scripts/setup-lerobot.sh   # lerobot 0.4.4 and 0.6.1, the clients the export tests load with
bash scripts/setup-tfds.sh      # tensorflow-datasets, the client the RLDS export tests load with
cargo test --workspace --all-targets --locked "$@"
# The Python package's tests run the binaries cargo test just built (`--all-targets` builds
# the examples, among them the parity reference); python/tests/conftest.py builds them with
# cargo itself when these variables are unset.
# `cargo test` builds the examples as test harnesses only; build them as binaries here with the
# same feature set (examples see dev-dependencies, as tests do), so nothing is recompiled and
# pytest finds target/debug/examples/parity_reference instead of building it with other features.
cargo build --workspace --examples --locked "$@"
target=${CARGO_TARGET_DIR:-target}
case "$target" in /*) ;; *) target="$PWD/$target" ;; esac
profile=debug
for arg in "$@"; do [ "$arg" = --release ] && profile=release; done
if [ -x "$target/$profile/viewbank" ] && [ -x "$target/$profile/examples/parity_reference" ]; then
  export VIEWBANK_BIN="$target/$profile/viewbank"
  export VIEWBANK_PARITY_BIN="$target/$profile/examples/parity_reference"
fi
.venv/bin/python -m pytest -q -p no:cacheprovider python/tests
