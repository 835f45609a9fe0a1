#!/usr/bin/env python3
"""Large synthetic inputs for scripts/bench/load_scale.sh (start-up cost per partition task).

    .venv/bin/python scripts/bench/make_large_inputs.py --frames 1000000 --out /tmp/vb-large

writes OUT/manifest/ (viewbank's format: fixtures/tabletop's cameras and images, and a
frames.jsonl of FRAMES lines, each with actions 8x8 and state 8, like a real manifest) and
OUT/lerobot/ (a LeRobot v3.0 dataset of FRAMES rows in episodes of 500: meta/info.json, the
episode and task parquets, data parquets of 100k rows in row groups of 10k, with `action`,
`observation.state` and the columns LeRobot always has; the video files are not written: the
benchmark measures loading, which never opens them). Needs numpy and pyarrow.
"""
import argparse
import json
import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "..", "..", "fixtures")


def manifest(out, frames):
    os.makedirs(out, exist_ok=True)
    for d in ("rgb", "depth"):
        shutil.copytree(os.path.join(FIXTURES, "tabletop", d), os.path.join(out, d), dirs_exist_ok=True)
    shutil.copy(os.path.join(FIXTURES, "tabletop", "cameras.json"), out)
    actions = json.dumps([[0.3, -0.05, 0.1, 1.0, 0.0, 0.0, 0.0, 1.0]] * 8)
    state = json.dumps([0.3, -0.05, 0.12, 1.0, 0.0, 0.0, 0.0, 1.0])
    with open(os.path.join(out, "frames.jsonl"), "w") as f:
        for i in range(frames):
            f.write(f'{{"id": "ep{i // 500:05d}/{i % 500:03d}", "camera": "front", '
                    f'"image": "rgb/ep0_000.png", "depth": "depth/ep0_000.png", '
                    f'"episode": "ep{i // 500:05d}", "instruction": "pick up the green block", '
                    f'"actions": {actions}, "state": {state}}}\n')


def lerobot(out, frames, episode_len=500, file_rows=100_000, group_rows=10_000):
    info = json.load(open(os.path.join(FIXTURES, "lerobot", "v30", "meta", "info.json")))
    for k in ("observation.images.side", "observation.front.intrinsics", "observation.front.robot_from_cam",
              "observation.side.intrinsics", "observation.side.extrinsics"):
        info["features"].pop(k, None)
    episodes = (frames + episode_len - 1) // episode_len
    info.update(total_episodes=episodes, total_frames=frames)
    os.makedirs(os.path.join(out, "meta", "episodes", "chunk-000"), exist_ok=True)
    json.dump(info, open(os.path.join(out, "meta", "info.json"), "w"), indent=2)
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()),
                             "__index_level_0__": pa.array(["pick up the green block"], pa.large_string())}),
                   os.path.join(out, "meta", "tasks.parquet"))
    starts = np.arange(episodes) * episode_len
    lengths = np.minimum(episode_len, frames - starts)
    file_of = starts // file_rows
    fps = info["fps"]
    ep = {
        "episode_index": pa.array(np.arange(episodes), pa.int64()),
        "length": pa.array(lengths, pa.int64()),
        "dataset_from_index": pa.array(starts, pa.int64()),
        "dataset_to_index": pa.array(starts + lengths, pa.int64()),
        "data/chunk_index": pa.array(np.zeros(episodes, np.int64)),
        "data/file_index": pa.array(file_of),
        "videos/observation.images.front/chunk_index": pa.array(np.zeros(episodes, np.int64)),
        "videos/observation.images.front/file_index": pa.array(file_of),
        "videos/observation.images.front/from_timestamp": pa.array((starts % file_rows) / fps),
        "videos/observation.images.front/to_timestamp": pa.array((starts % file_rows + lengths) / fps),
    }
    pq.write_table(pa.table(ep), os.path.join(out, "meta", "episodes", "chunk-000", "file-000.parquet"))
    os.makedirs(os.path.join(out, "data", "chunk-000"), exist_ok=True)
    vec8 = pa.list_(pa.float32(), 8)
    for f in range((frames + file_rows - 1) // file_rows):
        idx = np.arange(f * file_rows, min(frames, (f + 1) * file_rows))
        n = len(idx)
        values = np.tile(np.array([0.3, -0.05, 0.1, 1, 0, 0, 0, 1], np.float32), n)
        table = pa.table({
            "action": pa.FixedSizeListArray.from_arrays(pa.array(values), 8),
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(values), 8),
            "timestamp": pa.array((idx % episode_len) / fps, pa.float32()),
            "frame_index": pa.array(idx % episode_len, pa.int64()),
            "episode_index": pa.array(idx // episode_len, pa.int64()),
            "index": pa.array(idx, pa.int64()),
            "task_index": pa.array(np.zeros(n, np.int64)),
        })
        assert table.schema.field("action").type == vec8
        pq.write_table(table, os.path.join(out, "data", "chunk-000", f"file-{f:03d}.parquet"),
                       row_group_size=group_rows, compression="snappy")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1_000_000)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    manifest(os.path.join(a.out, "manifest"), a.frames)
    lerobot(os.path.join(a.out, "lerobot"), a.frames)


if __name__ == "__main__":
    main()
