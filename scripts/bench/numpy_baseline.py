#!/usr/bin/env python3
"""A vectorized NumPy implementation of `viewbank generate`'s contract: what a user would write
instead. Same dataset format, same conventions (docs/FORMAT.md), same defaults, same tensors
written with the `safetensors` package.

Per frame: unproject the valid depth with K; sample cam_k_from_cam uniformly in the bounded set
(t uniform in the ball's volume, R Haar-restricted to the angle ball); z-buffer splat each
candidate by sorting the points by depth and keeping the first of each pixel (np.unique on the
sorted pixel indices); keep candidates with coverage >= min, until `views` are kept; compose
cam_k_from_robot. Shards of `frames_per_shard` frames. Randomness: numpy's default_rng seeded
from (seed, frame id); its draws differ from viewbank's ChaCha8, so banks are not byte-equal.

usage: numpy_baseline.py DATASET OUT [--views 10] [--min-coverage 0.6] [--max-attempts 100]
       [--max-translation 0.15] [--max-rotation 10] [--frames-per-shard 16] [--seed 0]
"""
import argparse
import hashlib
import json
import os
import time

import numpy as np
from PIL import Image
from safetensors.numpy import save_file


def pose(v):
    if isinstance(v, list):
        return np.array(v, dtype=np.float64)
    x, y, z, w = np.array(v["quaternion_xyzw"], dtype=np.float64) / np.linalg.norm(v["quaternion_xyzw"])
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, v["translation"]
    return m


def cam_from_robot(entry, fallback=None):
    if "cam_from_robot" in entry:
        return pose(entry["cam_from_robot"])
    if "robot_from_cam" in entry:
        return np.linalg.inv(pose(entry["robot_from_cam"]))
    return fallback


def sample(rng, max_t, max_r_deg):
    d = rng.normal(size=3)
    t = d / np.linalg.norm(d) * max_t * rng.random() ** (1 / 3)
    b = np.radians(max_r_deg)
    target = rng.random() * (b - np.sin(b))  # invert theta - sin(theta)
    lo, hi = 0.0, b
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid - np.sin(mid) < target else (lo, mid)
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = 0.5 * (lo + hi)
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx
    m[:3, 3] = t
    return m


def splat(xyz, rgb, delta, k, w, h):
    p = xyz @ delta[:3, :3].T + delta[:3, 3]
    z = p[:, 2]
    front = z > 0
    p, z, col_src = p[front], z[front], rgb[front]
    u = np.floor((k[0, 0] * p[:, 0] + k[0, 1] * p[:, 1]) / z + k[0, 2] + 0.5).astype(np.int64)
    v = np.floor(k[1, 1] * p[:, 1] / z + k[1, 2] + 0.5).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    pix, z, col_src = (v * w + u)[inside], z[inside], col_src[inside]
    order = np.argsort(z, kind="stable")
    first_pix, first = np.unique(pix[order], return_index=True)
    img = np.zeros((h * w, 3), np.uint8)
    mask = np.zeros(h * w, bool)
    img[first_pix] = col_src[order[first]]
    mask[first_pix] = True
    return img.reshape(h, w, 3), mask.reshape(h, w)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--min-coverage", type=float, default=0.6)
    ap.add_argument("--max-attempts", type=int, default=100)
    ap.add_argument("--max-translation", type=float, default=0.15)
    ap.add_argument("--max-rotation", type=float, default=10.0)
    ap.add_argument("--frames-per-shard", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    t0 = time.time()
    cams = json.load(open(os.path.join(a.dataset, "cameras.json")))
    frames = [json.loads(l) for l in open(os.path.join(a.dataset, "frames.jsonl")) if l.strip()]
    os.makedirs(a.out, exist_ok=True)
    written = failed = 0
    for s in range(0, len(frames), a.frames_per_shard):
        out = {k: [] for k in ["source_image", "views", "masks", "coverage", "cam_k_from_cam",
                               "cam_k_from_robot", "cam_from_robot", "intrinsics", "frame_index",
                               "actions", "state"]}
        ids = []
        for fi in range(s, min(s + a.frames_per_shard, len(frames))):
            f = frames[fi]
            cam = cams[f["camera"]]
            k = np.array(f.get("K", cam["K"]), dtype=np.float64)
            c_r = cam_from_robot(f, cam_from_robot(cam))
            img = np.asarray(Image.open(os.path.join(a.dataset, f["image"])).convert("RGB"))
            dpath = os.path.join(a.dataset, f["depth"])
            if dpath.endswith(".npy"):
                depth = np.load(dpath).astype(np.float64)
            else:
                depth = np.asarray(Image.open(dpath), dtype=np.float64) * cam.get("depth_scale", 0.001)
            h, w = depth.shape
            rows, cols = np.mgrid[0:h, 0:w]
            valid = np.isfinite(depth) & (depth > 0)
            d = depth[valid]
            y = (rows[valid] - k[1, 2]) / k[1, 1]
            x = (cols[valid] - k[0, 2] - k[0, 1] * y) / k[0, 0]
            xyz = np.stack([x * d, y * d, d], axis=1)
            rgb = img[valid]
            seed = int.from_bytes(hashlib.sha256(f"{a.seed}/{f['id']}".encode()).digest()[:8], "little")
            rng = np.random.default_rng(seed)
            kept = []
            for _ in range(a.max_attempts):
                delta = sample(rng, a.max_translation, a.max_rotation)
                view, mask = splat(xyz, rgb, delta, k, w, h)
                cov = np.float32(mask.mean())
                if cov >= a.min_coverage:
                    kept.append((delta, view, mask, cov))
                    if len(kept) == a.views:
                        break
            if len(kept) < a.views:
                failed += 1
                continue
            ids.append(f["id"])
            out["source_image"].append(img)
            out["views"].append(np.stack([v for _, v, _, _ in kept]))
            out["masks"].append(np.stack([m for _, _, m, _ in kept]))
            out["coverage"].append(np.array([c for *_, c in kept], np.float32))
            out["cam_k_from_cam"].append(np.stack([dl for dl, *_ in kept]))
            out["cam_k_from_robot"].append(np.stack([dl @ c_r for dl, *_ in kept]))
            out["cam_from_robot"].append(c_r)
            out["intrinsics"].append(k)
            out["frame_index"].append(fi)
            if "actions" in f:
                out["actions"].append(np.array(f["actions"], np.float32))
            if "state" in f:
                out["state"].append(np.array(f["state"], np.float32))
        tensors = {name: np.ascontiguousarray(np.stack(v)) for name, v in out.items() if v}
        tensors["frame_index"] = tensors["frame_index"].astype(np.int64)
        save_file(tensors, os.path.join(a.out, f"shard-{s // a.frames_per_shard:05d}.safetensors"),
                  metadata={"format": "viewbank/1", "frame_ids": json.dumps(ids)})
        written += len(ids)
    print(json.dumps({"frames_written": written, "frames_failed": failed, "elapsed_s": time.time() - t0}))


if __name__ == "__main__":
    main()
