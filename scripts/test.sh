#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs what the tests need (the Python
# environment in .venv with numpy, safetensors, onnx and the onnxruntime wheel whose
# libonnxruntime.so the CLI loads), then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
cargo test --workspace --all-targets --locked "$@"
