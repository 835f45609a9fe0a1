#!/usr/bin/env bash
# Installs the real LeRobot clients that the export tests load datasets with, each in its own
# venv inside the repository (idempotent; stamps record what was installed):
#   .venv-lerobot-0.4.4  lerobot 0.4.4 on the default python3 (3.11), as most users have it;
#   .venv-lerobot-0.6.1  lerobot[dataset] 0.6.1 on Python 3.12 (lerobot >= 0.5 needs 3.12):
#                        $PYTHON312, else pyenv's 3.12.x, else python3.12 on PATH.
# Each pulls its own torch with CUDA wheels from PyPI (about 8 and 5 GB, a few minutes each).
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

install() { # DIR PYTHON REQUIREMENT
  local dir=$1 py=$2 req=$3
  if [ -f "$dir/.viewbank-reqs" ] && [ "$(cat "$dir/.viewbank-reqs")" = "$req" ]; then
    return
  fi
  rm -rf "$dir"
  "$py" -m venv "$dir"
  "$dir/bin/python" -m pip install -q "$req"
  "$dir/bin/python" -c 'import lerobot; from lerobot.datasets.lerobot_dataset import LeRobotDataset; print("setup-lerobot: lerobot", lerobot.__version__, "in '"$dir"'")'
  echo "$req" > "$dir/.viewbank-reqs"
}

find_python312() {
  if [ -n "${PYTHON312:-}" ]; then echo "$PYTHON312"; return; fi
  if command -v pyenv >/dev/null 2>&1; then
    local v
    v=$(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.[0-9]+)?$' | sort -V | tail -1 || true)
    if [ -n "$v" ]; then echo "$(pyenv root)/versions/$v/bin/python3"; return; fi
  fi
  if command -v python3.12 >/dev/null 2>&1; then command -v python3.12; return; fi
  echo "setup-lerobot: no Python 3.12 found (lerobot 0.6.1 needs it): set PYTHON312 or install it with pyenv" >&2
  exit 1
}

install .venv-lerobot-0.4.4 "${PYTHON:-python3}" "lerobot==0.4.4"
install .venv-lerobot-0.6.1 "$(find_python312)" "lerobot[dataset]==0.6.1"
