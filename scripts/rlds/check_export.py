"""Loads a `viewbank export --to rlds` dataset with the real tensorflow-datasets and dumps it.

Usage: python check_export.py EXPORT_DIR OUT_PREFIX

Loads EXPORT_DIR with `tfds.builder_from_directory(EXPORT_DIR).as_dataset(split="train",
shuffle_files=False)` (files and records in order) and writes what tfds decoded:
OUT_PREFIX.json (the dataset's episode count, its feature keys and every episode's metadata and
per-step values) and OUT_PREFIX.bin (every step image, uint8 HxWx3, episodes in order, steps
in order, cameras in the JSON's `cameras` order; then, when the dataset has them, the masks
HxW the same way). tests/export_rlds.rs compares both with the bank, byte for byte.
Prints one JSON line (versions, episodes, steps) and exits 1 with the reason on a load error.
"""

import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
import tensorflow_datasets as tfds  # noqa: E402


def main():
    root, prefix = sys.argv[1], sys.argv[2]
    builder = tfds.builder_from_directory(root)
    steps_feature = builder.info.features["steps"]
    obs = steps_feature.feature["observation"]
    cameras = sorted(k for k, f in obs.items() if isinstance(f, tfds.features.Image))
    vb = steps_feature.feature["viewbank"]
    masks = all("mask" in vb[c] for c in cameras) if cameras else False
    ds = builder.as_dataset(split="train", shuffle_files=False)
    episodes = []
    images = bytearray()
    mask_bytes = bytearray()
    n_steps = 0
    for ep in tfds.as_numpy(ds):
        md = ep["episode_metadata"]
        e = {
            "file_path": md["file_path"].decode(),
            "view": int(md["viewbank"]["view"]),
            "source_episode": md["viewbank"]["source_episode"].decode(),
            "source_episode_index": int(md["viewbank"]["source_episode_index"]),
            "steps": [],
        }
        for st in ep["steps"]:
            s = {
                "is_first": bool(st["is_first"]),
                "is_last": bool(st["is_last"]),
                "is_terminal": bool(st["is_terminal"]),
                "reward": float(st["reward"]),
                "discount": float(st["discount"]),
                "view": int(st["viewbank"]["view"]),
                "language_instruction": st["language_instruction"].decode(),
                "cam_from_robot": {c: st["viewbank"][c]["cam_from_robot"].astype(float).reshape(-1).tolist() for c in cameras},
                "intrinsics": {c: st["viewbank"][c]["intrinsics"].astype(float).reshape(-1).tolist() for c in cameras},
            }
            if "action" in st:
                s["action"] = st["action"].astype(float).tolist()
            if "state" in st["observation"]:
                s["state"] = st["observation"]["state"].astype(float).tolist()
            for c in cameras:
                img = st["observation"][c]
                if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                    print(f"check_export: {c} decoded as {img.dtype} {img.shape}", file=sys.stderr)
                    sys.exit(1)
                images += img.tobytes()
                if masks:
                    mask_bytes += st["viewbank"][c]["mask"][..., 0].tobytes()
            e["steps"].append(s)
            n_steps += 1
        episodes.append(e)
    out = {
        "tensorflow": tf.__version__,
        "tfds": tfds.__version__,
        "name": builder.info.name,
        "episodes": len(episodes),
        "cameras": cameras,
        "masks": masks,
        "data": episodes,
    }
    with open(prefix + ".json", "w") as f:
        json.dump(out, f)
    with open(prefix + ".bin", "wb") as f:
        f.write(bytes(images))
        f.write(bytes(mask_bytes))
    print(json.dumps({"tensorflow": tf.__version__, "tfds": tfds.__version__, "episodes": len(episodes), "steps": n_steps}))


if __name__ == "__main__":
    main()
