#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs what the tests need (the Python
# environment in .venv with numpy, safetensors, onnx, the onnxruntime wheel whose
# libonnxruntime.so the CLI loads, torch, pytest and the python/ package), then runs every
# test of the workspace, then the Python package's tests (python/tests) against the debug
# binaries that cargo test built.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
cargo test --workspace --all-targets --locked "$@"
target=${CARGO_TARGET_DIR:-target}
case "$target" in /*) ;; *) target="$PWD/$target" ;; esac
# `--all-targets` built the examples too; this is a no-op unless "$@" changed the profile.
cargo build --locked -q -p viewbank --bin viewbank -p viewbank-train --example parity_reference
VIEWBANK_BIN="$target/debug/viewbank" \
VIEWBANK_PARITY_BIN="$target/debug/examples/parity_reference" \
  .venv/bin/python -m pytest -q -p no:cacheprovider python/tests
