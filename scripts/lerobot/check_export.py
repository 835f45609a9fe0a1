"""Loads a `viewbank export --to lerobot` dataset with the real lerobot and checks it.

Usage: python check_export.py EXPORT_DIR EXPECTED_JSON [MIN_PSNR_DB]

EXPECTED_JSON (written by tests/export_lerobot.rs from the bank): repo_id, frames, episodes and
samples, each with the row's global index, the values every column must have and, per
camera, a PNG of the bank's image (the original or view k). Checks: len() and the episode
count; per sample every scalar and matrix column equal (float32), the task string, and each
camera's decoded frame within the codec (PSNR >= MIN_PSNR_DB, default 35) and at least 3 dB
closer to its own image than to every other copy's image of the same row (the originals and
the other views: the frame is the right one, not merely a similar one). Prints one JSON line
(lerobot's version, the lowest PSNR, the smallest margin) and exits 1 with the reason on any
mismatch.
"""

import json
import math
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot  # noqa: E402
import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from PIL import Image  # noqa: E402


def fail(msg):
    print(f"check_export: lerobot {lerobot.__version__}: {msg}", file=sys.stderr)
    sys.exit(1)


def load(png):
    return np.asarray(Image.open(png).convert("RGB"), dtype=np.float64)


def psnr(a, b):
    mse = float(((a - b) ** 2).mean())
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def main():
    root, expected_path = sys.argv[1], sys.argv[2]
    min_psnr = float(sys.argv[3]) if len(sys.argv) > 3 else 35.0
    exp = json.load(open(expected_path))
    ds = LeRobotDataset(exp["repo_id"], root=root, video_backend="pyav")
    if len(ds) != exp["frames"]:
        fail(f"len() is {len(ds)}, expected {exp['frames']}")
    if ds.num_episodes != exp["episodes"]:
        fail(f"{ds.num_episodes} episodes, expected {exp['episodes']}")
    lowest = math.inf
    margin = math.inf
    for s in exp["samples"]:
        item = ds[s["index"]]
        where = f"row {s['index']}"
        for key, want in s["ints"].items():
            if int(item[key]) != want:
                fail(f"{where}: {key} is {int(item[key])}, expected {want}")
        for key, want in s["floats"].items():
            got = np.asarray(item[key], dtype=np.float64).reshape(-1)
            want = np.asarray(want, dtype=np.float32).astype(np.float64).reshape(-1)
            if got.shape != want.shape or not np.allclose(got, want, rtol=0, atol=1e-6):
                fail(f"{where}: {key} is {got.tolist()}, expected {want.tolist()}")
        if item["task"] != s["task"]:
            fail(f"{where}: task is {item['task']!r}, expected {s['task']!r}")
        for cam, pngs in s["images"].items():
            got = np.round(item[cam].numpy().transpose(1, 2, 0) * 255.0)
            want = load(pngs["want"])
            if got.shape != want.shape:
                fail(f"{where}: {cam} has shape {got.shape}, expected {want.shape}")
            p = psnr(got, want)
            lowest = min(lowest, p)
            if p < min_psnr:
                fail(f"{where}: {cam} differs from the bank's image: PSNR {p:.2f} dB < {min_psnr}")
            for other in pngs["others"]:
                q = psnr(got, load(other))
                margin = min(margin, p - q)
                if p < q + 3.0:
                    fail(f"{where}: {cam} is as close to {other} ({q:.2f} dB) as to its own image ({p:.2f} dB)")
    print(json.dumps({"lerobot": lerobot.__version__, "samples": len(exp["samples"]),
                      "min_psnr_db": None if math.isinf(lowest) else round(lowest, 2),
                      "min_margin_db": None if math.isinf(margin) else round(margin, 2)}))


if __name__ == "__main__":
    main()
