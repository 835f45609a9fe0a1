#!/usr/bin/env bash
# Installs the real RLDS client that the RLDS export tests load datasets with:
# tensorflow-cpu and tensorflow-datasets (plus pillow) in .venv-tfds on the default python3
# (3.11), idempotent (a stamp records what was installed). About 1.9 GB, a minute or two.
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
dir=.venv-tfds
req="tensorflow-cpu==2.22.0 tensorflow-datasets==4.9.10 pillow"
if [ -f "$dir/.viewbank-reqs" ] && [ "$(cat "$dir/.viewbank-reqs")" = "$req" ]; then
  exit 0
fi
rm -rf "$dir"
"${PYTHON:-python3}" -m venv "$dir"
# shellcheck disable=SC2086
"$dir/bin/python" -m pip install -q $req
"$dir/bin/python" -c 'import tensorflow as tf, tensorflow_datasets as tfds; print("setup-tfds: tensorflow", tf.__version__, "tensorflow-datasets", tfds.__version__, "in '"$dir"'")'
echo "$req" > "$dir/.viewbank-reqs"
