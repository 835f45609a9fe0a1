"""viewbank.Bank: attributes, lazy frame reads, and one error class per failure."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
import safetensors
from safetensors.numpy import load_file

import viewbank
from viewbank import Bank

IDS = ["ep0/000", "ep0/001", "ep0/002", "ep1/000", "ep1/001", "ep1/002"]


def test_opens_with_the_index_attributes(bank_dir):
    bank = Bank(bank_dir, verify=True)
    index = json.loads((bank_dir / "index.json").read_text())
    assert len(bank) == 6 and bank.views == 10 and (bank.height, bank.width) == (72, 96)
    assert bank.frame_ids == IDS
    assert bank.config == index["config"] and bank.config["frames_per_shard"] == 2
    assert bank.num_shards == 3 and bank.shard_frames(1) == [2, 3]
    assert bank.failures == [] and bank.coverage == index["coverage"]
    assert 0 < bank.coverage["min"] <= bank.coverage["mean"] <= 1
    assert bank.episodes == ["ep0"] * 3 + ["ep1"] * 3
    assert bank.instructions[0] == "pick up the green block"
    assert (bank.horizon, bank.action_dim, bank.state_dim) == (8, 8, 8)


def test_frames_match_the_whole_shard(bank_dir):
    bank = Bank(bank_dir)
    for i in range(len(bank)):
        s, row = bank.locate(i)
        whole = load_file(str(bank_dir / bank.shard_files[s]))
        frame = bank[i]
        assert set(frame) == set(whole) | {"frame_id", "episode", "instruction"}
        for name, array in whole.items():
            assert frame[name].dtype == array.dtype, name
            assert frame[name].shape == array.shape[1:], name
            np.testing.assert_array_equal(frame[name], array[row], err_msg=name)
        assert frame["frame_id"] == IDS[i] and int(frame["frame_index"]) == i
        assert frame["episode"] == IDS[i][:3]
        for k in (0, 9):
            np.testing.assert_array_equal(bank.read(i, "views", view=k), whole["views"][row, k])
            np.testing.assert_array_equal(bank.cam_k_from_robot(i, k),
                                          whole["cam_k_from_robot"][row, k])


def test_negative_and_out_of_range_indices(bank_dir):
    bank = Bank(bank_dir)
    assert bank[-1]["frame_id"] == IDS[-1] and bank[-6]["frame_id"] == IDS[0]
    for bad in (6, -7, 100):
        with pytest.raises(viewbank.FrameIndexError):
            bank[bad]
    with pytest.raises(IndexError):  # also an IndexError, so iteration protocols stop
        bank[6]
    with pytest.raises(TypeError):
        bank[1.5]
    assert [f["frame_id"] for f in bank] == IDS
    with pytest.raises(viewbank.FrameIndexError):
        bank.read(0, "views", view=10)


def test_reads_one_frame_through_get_slice(bank_dir, monkeypatch):
    """bank[i] reads only frame i's slab of each tensor: every access is a get_slice indexed
    with a frame slice of length one, never a whole-tensor read."""
    calls = []
    real = safetensors.safe_open

    class Spy:
        def __init__(self, *a, **kw):
            self._f = real(*a, **kw)

        def get_tensor(self, name):  # pragma: no cover - must not be called
            calls.append(("get_tensor", name))
            return self._f.get_tensor(name)

        def get_slice(self, name):
            sl = self._f.get_slice(name)

            class S:
                def __getitem__(_, idx):
                    calls.append(("slice", name, idx))
                    return sl[idx]

            return S()

    monkeypatch.setattr(safetensors, "safe_open", Spy)
    bank = Bank(bank_dir)
    frame = bank[3]
    assert frame["views"].shape == (10, 72, 96, 3)
    assert calls and all(c[0] == "slice" for c in calls)
    for _, _, idx in calls:
        first = idx[0] if isinstance(idx, tuple) else idx
        assert isinstance(first, slice) and first.stop - first.start == 1, idx


def test_pickles_without_open_handles(bank_dir):
    bank = Bank(bank_dir)
    before = bank[2]["source_image"]
    assert bank._handles  # a handle is open now
    clone = pickle.loads(pickle.dumps(bank))
    assert not clone._handles
    np.testing.assert_array_equal(clone[2]["source_image"], before)


def _edit_index(bank, fn):
    path = bank / "index.json"
    index = json.loads(path.read_text())
    fn(index)
    path.write_text(json.dumps(index))


def test_wrong_format_version(bank_copy):
    _edit_index(bank_copy, lambda ix: ix.update(format="viewbank/2"))
    with pytest.raises(viewbank.FormatVersionError) as e:
        Bank(bank_copy)
    assert "viewbank/2" in str(e.value) and isinstance(e.value, viewbank.BankError)


def test_config_mismatch(bank_copy):
    _edit_index(bank_copy, lambda ix: ix["config"].update(seed=12345))
    with pytest.raises(viewbank.ConfigMismatchError):
        Bank(bank_copy)


def test_missing_index_and_missing_shard(bank_copy, tmp_path):
    with pytest.raises(viewbank.InvalidIndexError):
        Bank(tmp_path / "nowhere")
    (bank_copy / "shard-00001.safetensors").unlink()
    with pytest.raises(viewbank.MissingShardError) as e:
        Bank(bank_copy)
    assert "shard-00001" in str(e.value)


def test_truncated_shard(bank_copy):
    path = bank_copy / "shard-00002.safetensors"
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    with pytest.raises(viewbank.ShardSizeError):
        Bank(bank_copy)


def _flip_last_byte(path):
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))


def test_blake3_mismatch_only_with_verify(bank_copy):
    # viewbank writes BLAKE3 digests (index key "blake3").
    _flip_last_byte(bank_copy / "shard-00000.safetensors")
    Bank(bank_copy)  # sizes and headers are intact
    with pytest.raises(viewbank.DigestMismatchError) as e:
        Bank(bank_copy, verify=True)
    assert "blake3" in str(e.value)


def test_sha256_digests_of_older_banks_are_checked(bank_copy):
    def to_sha256(ix):
        for s in ix["shards"]:
            data = (bank_copy / s["file"]).read_bytes()
            import blake3
            assert s["blake3"] == blake3.blake3(data).hexdigest()
            s["sha256"] = hashlib.sha256(data).hexdigest()
            del s["blake3"]

    _edit_index(bank_copy, to_sha256)
    Bank(bank_copy, verify=True)
    _flip_last_byte(bank_copy / "shard-00001.safetensors")
    with pytest.raises(viewbank.DigestMismatchError) as e:
        Bank(bank_copy, verify=True)
    assert "sha256" in str(e.value)


def test_both_digests_are_checked(bank_copy):
    import blake3

    def add(ix):
        for s in ix["shards"]:
            data = (bank_copy / s["file"]).read_bytes()
            assert s["blake3"] == blake3.blake3(data).hexdigest()
            s["sha256"] = "0" * 64  # wrong, while blake3 is right

    _edit_index(bank_copy, add)
    with pytest.raises(viewbank.DigestMismatchError) as e:
        Bank(bank_copy, verify=True)
    assert "sha256" in str(e.value)


def test_no_digest_with_verify(bank_copy):
    _edit_index(bank_copy, lambda ix: [s.pop("blake3") for s in ix["shards"]])
    Bank(bank_copy)
    with pytest.raises(viewbank.DigestUnavailableError):
        Bank(bank_copy, verify=True)


def test_shard_format_version(bank_copy):
    # Rewrite shard 0's metadata format (same length, so offsets hold).
    path = bank_copy / "shard-00000.safetensors"
    data = path.read_bytes()
    assert data.count(b'"viewbank/1"') >= 1
    path.write_bytes(data.replace(b'"format":"viewbank/1"', b'"format":"viewbank/9"', 1))
    with pytest.raises(viewbank.FormatVersionError):
        Bank(bank_copy)


def test_split_matches_the_rust_rule(bank_dir):
    bank = Bank(bank_dir)
    assert viewbank.split(bank, 0.2) == ([0, 1, 2], [3, 4, 5])
    assert viewbank.split(bank, 0.0) == (list(range(6)), [])
    assert viewbank.split(bank, 0.9) == ([0, 1, 2], [3, 4, 5])  # at most all groups but one
    with pytest.raises(ValueError):
        viewbank.split(bank, 1.0)
