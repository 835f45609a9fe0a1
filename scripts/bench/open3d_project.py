"""Open3D's `project_to_rgbd_image` on the kernels bench's work: the 640x480 frame of
benches/kernels.rs (same depth and colour formulas, same K), unprojected once, projected into
the same 10 views (read from `KERNELS_ONCE=views`, JSON on stdin). Prints one JSON line: the
median wall time (ms) of the 10 views over ROUNDS rounds (default 7), after one warm-up round.

Usage: KERNELS_ONCE=views target/release/deps/kernels-... | python open3d_project.py [ROUNDS]
Needs numpy and open3d-cpu (PyPI). Threads: Open3D's default; set OMP_NUM_THREADS=1 for one core.
"""

import json
import statistics
import sys
import time

import numpy as np
import open3d as o3d


def scene(w, h):
    """benches/kernels.rs `scene()`: a tilted plane 0.8-1.6 m away with box-sized steps."""
    i = np.arange(w * h)
    c, r = i % w, i // w
    step = np.where(((c // 80) + (r // 60)) % 3 == 0, np.float32(-0.1), np.float32(0.0))
    depth = (np.float32(0.8) + np.float32(0.8) * r.astype(np.float32) / np.float32(h) + step).astype(np.float32)
    rgb = ((np.arange(3 * w * h) * 7) % 251).astype(np.uint8).reshape(-1, 3)
    return depth, rgb


def main():
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 7
    spec = json.load(sys.stdin)
    w, h = spec["width"], spec["height"]
    fx, fy, cx, cy = spec["fx"], spec["fy"], spec["cx"], spec["cy"]
    depth, rgb = scene(w, h)
    i = np.arange(w * h)
    col, row = (i % w).astype(np.float64), (i // w).astype(np.float64)
    d = depth.astype(np.float64)
    pts = np.stack([(col - cx) / fx * d, (row - cy) / fy * d, d], axis=1).astype(np.float32)
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
    pcd.point.colors = o3d.core.Tensor(rgb.astype(np.float32) / 255.0)
    k = o3d.core.Tensor(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64))
    views = [o3d.core.Tensor(np.array(m, dtype=np.float64)) for m in spec["cam_k_from_cam"]]

    def ten_views():
        for m in views:
            img = pcd.project_to_rgbd_image(w, h, k, m, depth_scale=1.0, depth_max=100.0)
        return img

    img = ten_views()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        img = ten_views()
        times.append((time.perf_counter() - t0) * 1e3)
    valid = int((img.depth.as_tensor().numpy() > 0).sum())
    # ROUNDS = 0 stops after the warm-up (an instruction counter subtracts it from ROUNDS = 1).
    print(json.dumps({"open3d": o3d.__version__, "median_ms": statistics.median(times) if times else None,
                      "rounds_ms": [round(t, 2) for t in times], "last_view_valid_px": valid}))


if __name__ == "__main__":
    main()
