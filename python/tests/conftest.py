"""Fixtures: a bank generated from fixtures/tabletop by the viewbank binary, and the Rust
parity reference's output for it.

Binaries: ``VIEWBANK_BIN`` and ``VIEWBANK_PARITY_BIN`` when set (scripts/test.sh sets them to
the debug builds ``cargo test`` just made); otherwise they are built here with
``cargo build`` (debug) into ``$CARGO_TARGET_DIR`` (default ``target/``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "fixtures" / "tabletop"
#: 6 frames, 2 frames a shard: 3 shards, so that shard splitting is exercised.
FRAMES_PER_SHARD = 2


def _target_dir() -> Path:
    return Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))


def _cargo_build(args):
    cargo = shutil.which("cargo")
    if cargo is None:
        pytest.fail("cargo is not on PATH and VIEWBANK_BIN / VIEWBANK_PARITY_BIN are not set")
    subprocess.run([cargo, "build", "--locked", "-q", *args], cwd=REPO, check=True)


def _binary(env: str, rel: str, build_args) -> Path:
    if os.environ.get(env):
        path = Path(os.environ[env])
        if not path.is_file():
            pytest.fail(f"{env}={path} does not exist")
        return path
    _cargo_build(build_args)
    return _target_dir() / "debug" / rel


@pytest.fixture(scope="session")
def viewbank_bin() -> Path:
    return _binary("VIEWBANK_BIN", "viewbank", ["-p", "viewbank", "--bin", "viewbank"])


@pytest.fixture(scope="session")
def parity_bin() -> Path:
    return _binary("VIEWBANK_PARITY_BIN", "examples/parity_reference",
                   ["-p", "viewbank-train", "--example", "parity_reference"])


@pytest.fixture(scope="session")
def bank_dir(tmp_path_factory, viewbank_bin) -> Path:
    out = tmp_path_factory.mktemp("bank") / "bank"
    subprocess.run(
        [str(viewbank_bin), "generate", str(FIXTURES), "--out", str(out), "--quiet",
         "--frames-per-shard", str(FRAMES_PER_SHARD)],
        check=True,
    )
    return out


@pytest.fixture(scope="session")
def parity(tmp_path_factory, bank_dir, parity_bin) -> dict:
    out = tmp_path_factory.mktemp("parity") / "parity.json"
    subprocess.run([str(parity_bin), str(bank_dir), str(out)], check=True)
    return json.loads(out.read_text())


@pytest.fixture
def bank_copy(tmp_path, bank_dir) -> Path:
    """A private copy of the bank, to break."""
    dst = tmp_path / "bank"
    shutil.copytree(bank_dir, dst)
    return dst
