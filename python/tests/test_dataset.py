"""ViewBankDataset / ViewBankSampler / ViewBankIterable: keys, values, pairing per epoch,
DataLoader workers (fork and spawn), shard splitting; and the README snippet."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import viewbank
from viewbank import Bank, geometry
from viewbank.torch import ViewBankDataset, ViewBankIterable, ViewBankSampler

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bank(bank_dir):
    return Bank(bank_dir)


def test_item_keys_shapes_dtypes_and_values(bank):
    ds = ViewBankDataset(bank, seed=3, camera="front")
    item = ds[4]
    k = int(item["observation.synth.view_index"])
    expect = {
        "observation.images.front": ((3, 72, 96), torch.float32),
        "observation.images.front.synth": ((3, 72, 96), torch.float32),
        "observation.images.front.synth_mask": ((72, 96), torch.bool),
        "observation.cam_from_robot": ((4, 4), torch.float64),
        "observation.synth.cam_from_robot": ((4, 4), torch.float64),
        "observation.intrinsics": ((3, 3), torch.float64),
        "observation.synth.view_index": ((), torch.int64),
        "observation.state": ((8,), torch.float32),
        "observation.state.synth": ((8,), torch.float32),
        "action": ((8, 8), torch.float32),
        "action.synth": ((8, 8), torch.float32),
        "action_is_pad": ((8,), torch.bool),
        "episode_index": ((), torch.int64),
        "frame_index": ((), torch.int64),
        "index": ((), torch.int64),
    }
    assert set(item) == set(expect) | {"task", "frame_id"}
    for key, (shape, dtype) in expect.items():
        assert tuple(item[key].shape) == shape and item[key].dtype == dtype, key
    frame = bank[4]
    np.testing.assert_array_equal(item["observation.images.front"].permute(1, 2, 0).numpy(),
                                  frame["source_image"].astype(np.float32) / 255)
    np.testing.assert_array_equal(item["observation.images.front.synth"].permute(1, 2, 0).numpy(),
                                  frame["views"][k].astype(np.float32) / 255)
    np.testing.assert_array_equal(item["observation.images.front.synth_mask"].numpy(),
                                  frame["masks"][k])
    np.testing.assert_array_equal(item["observation.synth.cam_from_robot"].numpy(),
                                  frame["cam_k_from_robot"][k])
    want = geometry.robot_to_camera(frame["actions"], frame["cam_from_robot"])
    np.testing.assert_allclose(item["action"].numpy(), want.astype(np.float32), rtol=0, atol=0)
    want_s = geometry.robot_to_camera(frame["actions"], frame["cam_k_from_robot"][k])
    np.testing.assert_allclose(item["action.synth"].numpy(), want_s.astype(np.float32), rtol=0,
                               atol=0)
    np.testing.assert_allclose(item["observation.state"].numpy(),
                               geometry.state_to_camera(frame["state"], frame["cam_from_robot"]),
                               atol=1e-6)
    assert not item["action_is_pad"].any()
    assert item["task"] == frame["instruction"] and item["frame_id"] == "ep1/001"
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 4


def test_robot_frame_and_original_only(bank):
    ds = ViewBankDataset(bank, pairs=False, action_frame="robot")
    item = ds[0]
    assert not any(key.endswith(".synth") or ".synth." in key for key in item)
    np.testing.assert_array_equal(item["action"].numpy(), bank.actions(0))
    np.testing.assert_array_equal(item["observation.state"].numpy(), bank.state(0))
    delta = ViewBankDataset(bank, kind="delta", state_frame="robot", dtype=torch.float64)[2]
    want = geometry.robot_to_camera(geometry.absolute_to_delta(bank.actions(2), bank.state(2)),
                                    bank.cam_from_robot(2), "delta")
    np.testing.assert_allclose(delta["action"].numpy(), want, rtol=1e-12, atol=1e-15)


def test_pairs_are_reproducible_and_change_every_epoch(bank):
    a = ViewBankDataset(bank, seed=11)
    b = ViewBankDataset(bank, seed=11)
    views = lambda ds: [int(ds[i]["observation.synth.view_index"]) for i in range(len(ds))]  # noqa
    first = views(a)
    assert first == views(b)
    per_epoch = []
    for e in range(6):
        a.set_epoch(e)
        per_epoch.append(views(a))
        assert per_epoch[-1] == [a.view_for(i, e) for i in range(6)]
    assert per_epoch[0] == first
    assert len({tuple(v) for v in per_epoch}) > 1
    assert views(ViewBankDataset(bank, seed=12)) != first or \
        ViewBankDataset(bank, seed=12).order(0) != a.order(0)
    # (epoch, i) keys pin the epoch regardless of set_epoch
    a.set_epoch(0)
    assert int(a[(3, 2)]["observation.synth.view_index"]) == per_epoch[3][2]


def test_pairs_are_the_rust_samplers(parity, bank):
    for ref in parity["samplers"]:
        ds = ViewBankDataset(bank, frames=ref["frames"], seed=ref["seed"])
        stream = [tuple(it) for b in ref["batches"] for it in b]
        n = len(ref["frames"])
        for e in range(len(stream) // n):
            assert ds.pairs_for_epoch(e) == stream[e * n:(e + 1) * n]
            sampler = ViewBankSampler(ds)
            sampler.set_epoch(e)
            keys = list(sampler)
            got = [(ds.frames[i], int(ds[key]["observation.synth.view_index"]))
                   for key in keys for i in [key[1]]]
            assert got == stream[e * n:(e + 1) * n]


def collect(loader):
    out = []
    for batch in loader:
        for j in range(len(batch["frame_id"])):
            out.append((batch["frame_id"][j], int(batch["observation.synth.view_index"][j]),
                        float(batch["action.synth"][j].sum()),
                        float(batch["observation.images.cam.synth"][j].sum())))
    return out


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_dataloader_workers(bank_dir, context):
    ds = ViewBankDataset(str(bank_dir), seed=5)
    ds.bank[0]  # open a handle in the parent: workers must not inherit it
    if context == "fork":  # (spawn starts workers slowly: one loader only)
        ds.set_epoch(2)
        want = collect(DataLoader(ds, batch_size=4, num_workers=0))
        got = collect(DataLoader(ds, batch_size=4, num_workers=2,
                                 multiprocessing_context=context))
        assert got == want and len(got) == 6
    sampler = ViewBankSampler(ds)
    sampler.set_epoch(4)
    single = collect(DataLoader(ds, batch_size=3, sampler=sampler))
    multi = collect(DataLoader(ds, batch_size=3, sampler=sampler, num_workers=2,
                               multiprocessing_context=context, persistent_workers=True))
    assert single == multi


def test_iterable_splits_by_shard(bank_dir):
    bank = Bank(bank_dir)
    assert bank.num_shards == 3
    full = ViewBankDataset(bank, seed=9)
    full.set_epoch(1)
    want = {full.frames[i]: int(full[i]["observation.synth.view_index"]) for i in range(6)}
    seen = Counter()
    for rank in range(2):
        it = ViewBankIterable(bank, seed=9, rank=rank, world_size=2)
        it.set_epoch(1)
        # two workers per rank: 4 readers over 3 shards, each shard read by one reader only
        items = collect(DataLoader(it, batch_size=2, num_workers=2))
        for fid, view, _, _ in items:
            i = bank.frame_ids.index(fid)
            assert want[i] == view
            seen[i] += 1
        # readers 2·rank and 2·rank + 1 of 4: shards s with s mod 4 among them
        shards_of = {bank.locate(bank.frame_ids.index(f))[0] for f, *_ in items}
        assert shards_of == {s for s in range(3) if s % 4 in (2 * rank, 2 * rank + 1)}
    assert seen == Counter({i: 1 for i in range(6)})
    # single process: every frame once, in the epoch's Rust order
    it = ViewBankIterable(bank, seed=9)
    it.set_epoch(1)
    assert [int(x["index"]) for x in it] == [full.frames[i] for i in full.order(1)]


def test_bad_arguments(bank):
    with pytest.raises(ValueError):
        ViewBankDataset(bank, action_frame="world")
    with pytest.raises(ValueError):
        ViewBankDataset(bank, frames=[])
    with pytest.raises(viewbank.FrameIndexError):
        ViewBankDataset(bank, frames=[0, 99])
    with pytest.raises(IndexError):
        ViewBankDataset(bank)[6]


def test_readme_snippet_runs(bank_dir, tmp_path):
    """The README's Python snippet, run as written from a directory whose bank/ is the test
    bank (the demo bank's layout)."""
    text = (REPO / "README.md").read_text()
    m = re.search(r"<!-- python-snippet -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md lacks the marked python snippet"
    (tmp_path / "bank").symlink_to(bank_dir)
    script = tmp_path / "snippet.py"
    script.write_text(m.group(1))
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "torch.Size([4, 3, 72, 96]) torch.Size([4, 3, 72, 96]) torch.Size([4, 8, 8])" \
        in out.stdout, out.stdout


def test_train_example_runs(bank_dir):
    out = subprocess.run(
        [sys.executable, str(REPO / "examples/python/train_torch.py"), "--bank", str(bank_dir),
         "--steps", "30", "--batch", "4"],
        capture_output=True, text=True, timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "step   30" in out.stdout and "held-out open-loop translation error" in out.stdout
    assert "training open-loop translation error" in out.stdout


def test_iterable_reads_rank_and_world_from_torch_distributed(bank_dir, tmp_path, monkeypatch):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'rendezvous'}", rank=0,
                            world_size=1)
    try:
        it = ViewBankIterable(str(bank_dir), seed=1, shuffle=False)
        assert [int(x["index"]) for x in it] == list(range(6))
        # As rank 1 of 2 (one process stands in for it): shard 1 only, frames 2 and 3.
        monkeypatch.setattr(dist, "get_rank", lambda *a, **kw: 1)
        monkeypatch.setattr(dist, "get_world_size", lambda *a, **kw: 2)
        assert [int(x["index"]) for x in it] == [2, 3]
    finally:
        monkeypatch.undo()
        dist.destroy_process_group()
