#!/usr/bin/env python3
"""Datasets of the camera-displacement benchmark (scripts/evidence/run.sh).

The task family: a tabletop like the fixtures' (textured table, back wall, 3-4 coloured blocks),
and the expert of scripts/make_fixtures.py (make_scene, render, expert_chunk, are reused as they
are; the K here has square pixels). The target is ALWAYS the red block; the other blocks are distractors of other
colours, so the target is identifiable from the image alone (the reference policy has no
language input). Each scene is one frame (its own episode): the robot `state` is a random start
end-effector pose [x, y, z, qx, qy, qz, qw, gripper] (robot frame, gripper 1 = open) and
`actions` is the expert's chunk of T absolute end-effector targets from it, moving above the red
block and down to its grasp point (top centre), where the gripper closes (the last target is the
grasp point with gripper 0).

Cameras: the OC-VLA++ paper's four calibrated poses (robot_from_cam translation, quaternion
xyzw). The paper's quaternions are rounded to 5 decimals (norms 1.0021, 0.9962, 1.0002, 1.0119,
beyond the dataset format's 1e-3 tolerance), so they are normalised and written normalised
(8 decimals). Every dataset carries its camera's true calibration.

    .venv/bin/python scripts/evidence/make_data.py --out DIR --train-scenes 600 \\
        --eval-scenes 60 --width 128 --height 96 --seed 0

writes DIR/train (train-scenes scenes seen from position 0) and DIR/eval-pos{0,1,2,3} (the same
eval-scenes held-out scenes, each seen from position k), each a viewbank input dataset
(cameras.json, frames.jsonl, rgb/, depth/ 16-bit PNG at 0.1 mm), plus DIR/data.json (the settings,
the normalised poses and their offsets from position 0). A scene is kept only when at least
--min-target-px pixels of the red block are visible from all four cameras, so an eval failure is
never "the target is out of view". Deterministic: scene s of split X is drawn from
numpy default_rng([seed, split id, s]) and nothing else.
"""
import argparse
import json
import os
import sys

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import make_fixtures as mf  # noqa: E402

TARGET = "red"
# The paper's camera-displacement table: robot_from_cam translation (m), quaternion xyzw.
POSITIONS = [
    ([1.14104, 0.64038, 0.87200], [0.41022, 0.81228, -0.39164, -0.15088]),
    ([1.12895, 0.74467, 0.83532], [0.41803, 0.78702, -0.40545, -0.18407]),
    ([0.97982, 0.77113, 0.79215], [0.30377, 0.83719, -0.43853, -0.12209]),
    ([0.88241, 0.80146, 0.86221], [0.22221, 0.89222, -0.40162, -0.13082]),
]
PAPER_OFFSETS = [(0.0, 0.0), (11.1, 5.1), (22.2, 14.0), (30.5, 23.4)]  # cm, degrees
FOCAL_96 = 135.0   # focal of a 96-pixel-wide render (the fixtures use 90: this zooms in 1.5x)
DEPTH_SCALE = 0.0001  # metres per 16-bit depth unit (0.1 mm; the scene is < 3 m away)
SPLITS = {"train": 1, "eval": 2}


def unit_quat(q):
    """The quaternion normalised and rounded to 8 decimals (what cameras.json gets)."""
    q = np.asarray(q, float)
    return [round(float(x), 8) for x in q / np.linalg.norm(q)]


def robot_from_cam(k):
    t, q = POSITIONS[k]
    return mf.make_pose(mf.quat_to_rot(unit_quat(q)), t)


def offsets():
    """(translation cm, rotation deg) of positions 0-3 from position 0."""
    p0, out = robot_from_cam(0), []
    for k in range(len(POSITIONS)):
        pk = robot_from_cam(k)
        d = np.linalg.norm(pk[:3, 3] - p0[:3, 3]) * 100
        c = np.clip((np.trace(p0[:3, :3].T @ pk[:3, :3]) - 1) / 2, -1, 1)
        out.append((float(d), float(np.degrees(np.arccos(c)))))
    return out


def red_scene(rng, chunk):
    """A fixtures-like scene (mf.make_scene's layout) whose target is the red block: layouts
    without red are redrawn; the start pose and the expert speed are recomputed for red."""
    while True:
        scene = mf.make_scene(rng, None, chunk)
        names = [b["name"] for b in scene["blocks"]]
        if TARGET in names:
            break
    c = scene["blocks"][names.index(TARGET)]["centre"]
    grasp = np.array([c[0], c[1], 2 * c[2]])
    ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.12, 0.25)
    start = np.concatenate([grasp[:2] + dist * np.array([np.cos(ang), np.sin(ang)]),
                            [rng.uniform(0.25, 0.35)],
                            mf.down_quat(rng.uniform(-np.pi / 4, np.pi / 4)), [1.0]])
    scene.update({"target": TARGET, "grasp": grasp.tolist(),
                  "pregrasp": np.round(grasp + [0, 0, mf.PREGRASP_DZ], 6).tolist(),
                  "start_state": (start.round(6) + 0.0).tolist()})
    scene["step"] = mf._path(scene, np.array(scene["start_state"][:3]))[2] / chunk
    return scene


# The robot, drawn as simple boxes so that every image shows where the camera is relative to
# the robot (as in every real dataset): a pedestal and a column at the robot frame's origin,
# and the gripper at the start state (fingertips at the end-effector point, palm and wrist
# above). Dark greys, never red: the target stays the only red thing in the image.
ROBOT_BASE = [
    {"name": "robot-base", "colour": [70, 70, 78], "centre": [0.0, 0.0, 0.06],
     "size": [0.18, 0.18, 0.12]},
    {"name": "robot-column", "colour": [95, 95, 105], "centre": [0.0, 0.0, 0.25],
     "size": [0.07, 0.07, 0.26]},
]


def gripper_boxes(state):
    """Boxes of the gripper at end-effector position state[:3], opened by state[7] (1 open)."""
    x, y, z = (float(v) for v in state[:3])
    half_gap = 0.012 + 0.014 * float(np.clip(state[7], 0.0, 1.0))
    finger = {"colour": [160, 160, 168], "size": [0.012, 0.012, 0.04]}
    return [
        {"name": "gripper-finger-a", "centre": [x - half_gap, y, z + 0.02], **finger},
        {"name": "gripper-finger-b", "centre": [x + half_gap, y, z + 0.02], **finger},
        {"name": "gripper-palm", "colour": [40, 40, 46], "centre": [x, y, z + 0.05],
         "size": [0.07, 0.03, 0.02]},
        {"name": "gripper-wrist", "colour": [55, 55, 62], "centre": [x, y, z + 0.10],
         "size": [0.03, 0.03, 0.08]},
    ]


def with_robot(scene):
    """The scene with the robot's boxes appended after the blocks (block indices, and so the
    target's label, are unchanged)."""
    out = dict(scene)
    out["blocks"] = list(scene["blocks"]) + ROBOT_BASE + gripper_boxes(scene["start_state"])
    return out


def target_pixels(scene, k_mat, cam_from_robot, w, h):
    _, _, lab = mf.render(scene, k_mat, cam_from_robot, w, h, labels=True)
    i = [b["name"] for b in scene["blocks"]].index(TARGET)
    return int((lab == 2 + i).sum())


def scenes(seed, split, n, chunk, k_mat, cams, w, h, min_px, robot=True):
    """n scenes of `split` whose red block shows >= min_px pixels in every camera of `cams`
    (with the robot drawn, which may hide it)."""
    out, s, rejected = [], 0, 0
    while len(out) < n:
        scene = red_scene(np.random.default_rng([seed, SPLITS[split], s]), chunk)
        if robot:
            scene = with_robot(scene)
        s += 1
        if min(target_pixels(scene, k_mat, m, w, h) for m in cams) >= min_px:
            out.append(scene)
        else:
            rejected += 1
    return out, rejected


def write_dataset(out, scenes_, k_mat, pos, w, h, chunk, prefix):
    """One viewbank input dataset: every scene seen from camera position `pos`."""
    for sub in ("rgb", "depth"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    t, q = POSITIONS[pos]
    cams = {f"pos{pos}": {"width": w, "height": h, "K": k_mat, "depth_scale": DEPTH_SCALE,
                          "robot_from_cam": {"translation": t, "quaternion_xyzw": unit_quat(q)}}}
    mf.dump_json(cams, os.path.join(out, "cameras.json"))
    cam_from_robot = np.linalg.inv(robot_from_cam(pos))
    lines = []
    for i, scene in enumerate(scenes_):
        state = np.array(scene["start_state"])
        chunk_ = mf.expert_chunk(scene, state, chunk)
        stem = f"{prefix}{i:05d}"
        rgb, depth = mf.render(scene, k_mat, cam_from_robot, w, h)
        Image.fromarray(rgb).save(os.path.join(out, "rgb", stem + ".png"), "PNG", compress_level=1)
        units = np.clip(np.round(depth / DEPTH_SCALE), 0, 65535).astype(np.uint16)
        Image.fromarray(units).save(os.path.join(out, "depth", stem + ".png"), "PNG",
                                    compress_level=1)
        lines.append(json.dumps({
            "id": stem, "episode": stem, "camera": f"pos{pos}", "image": f"rgb/{stem}.png",
            "depth": f"depth/{stem}.png", "instruction": f"pick up the {TARGET} block",
            "state": state.tolist(), "actions": chunk_.tolist()}))
    with open(os.path.join(out, "frames.jsonl"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--train-scenes", type=int, default=600)
    ap.add_argument("--eval-scenes", type=int, default=60)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--chunk", type=int, default=8, help="action chunk length T")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-target-px", type=int, default=12,
                    help="red-block pixels required in every camera (at --width x --height)")
    ap.add_argument("--no-robot", action="store_true",
                    help="do not draw the robot's base and gripper (the earlier benchmark)")
    a = ap.parse_args()
    w, h = a.width, a.height
    # Square pixels, focal FOCAL_96 per 96 pixels of width, principal point at the centre.
    f = FOCAL_96 * w / 96.0
    k_mat = [[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]]
    offs = offsets()
    for k, ((d, r), (pd, pr)) in enumerate(zip(offs, PAPER_OFFSETS)):
        print(f"position {k}: {d:5.1f} cm / {r:4.1f} deg from position 0 (paper: {pd} cm / {pr} deg)",
              file=sys.stderr)
        if abs(d - pd) > 0.06 or abs(r - pr) > 0.06:
            sys.exit(f"position {k}'s offset {d:.2f} cm / {r:.2f} deg differs from the paper's")
    cams = [np.linalg.inv(robot_from_cam(k)) for k in range(len(POSITIONS))]
    robot = not a.no_robot
    train, rej_t = scenes(a.seed, "train", a.train_scenes, a.chunk, k_mat, cams, w, h,
                          a.min_target_px, robot)
    evals, rej_e = scenes(a.seed, "eval", a.eval_scenes, a.chunk, k_mat, cams, w, h,
                          a.min_target_px, robot)
    write_dataset(os.path.join(a.out, "train"), train, k_mat, 0, w, h, a.chunk, "train")
    for k in range(len(POSITIONS)):
        write_dataset(os.path.join(a.out, f"eval-pos{k}"), evals, k_mat, k, w, h, a.chunk, "eval")
    info = {"target": TARGET, "width": w, "height": h, "K": k_mat, "chunk": a.chunk,
            "seed": a.seed, "train_scenes": a.train_scenes, "eval_scenes": a.eval_scenes,
            "rejected_scenes": {"train": rej_t, "eval": rej_e},
            "min_target_px": a.min_target_px, "robot_drawn": robot,
            "positions": [{"robot_from_cam": {"translation": t, "quaternion_xyzw": unit_quat(q)},
                           "offset_cm": round(d, 3), "offset_deg": round(r, 3)}
                          for (t, q), (d, r) in zip(POSITIONS, offs)]}
    mf.dump_json(info, os.path.join(a.out, "data.json"))
    print(f"wrote {a.train_scenes} training scenes (position 0) and {a.eval_scenes} eval scenes "
          f"x 4 positions to {a.out} ({rej_t + rej_e} scenes rejected: red block hidden)",
          file=sys.stderr)


if __name__ == "__main__":
    main()
