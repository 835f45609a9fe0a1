#!/usr/bin/env python3
"""Procedural RGB-D tabletop scenes for viewbank's test fixtures and benchmarks.

Writes a viewbank input dataset (cameras.json, frames.jsonl, RGB and depth files) of a textured
table, a back wall and 3-4 coloured axis-aligned blocks, rendered by exact analytic ray casting,
plus scene.json with the ground truth (not part of the input format).

    .venv/bin/python scripts/make_fixtures.py                  # regenerates fixtures/tabletop
    .venv/bin/python scripts/make_fixtures.py --out /tmp/bench --width 640 --height 480 \
        --frames 1000 --episodes 20                            # benchmark-sized dataset

Output is deterministic (numpy default_rng, fixed Pillow settings, no timestamps). Frames are
split evenly over episodes (consecutive control steps); even episodes use camera "front", odd ones
"side" except every step t % 3 == 1, which uses "front" with a per-frame K (focal 99 instead of 90
at 96x72). Global frame i gets a JPEG image when (i+1) % jpeg_every == 0 and a float32 .npy depth
when (i+1) % npy_every == 0; all else is PNG (RGB8, 16-bit depth in units of depth_scale).

Conventions (see CONVENTIONS.md):
- Camera frame is OpenCV: x right, y down, z forward; depth is the camera-frame z, not ray length.
- `a_from_b` maps points in frame b into frame a; `robot_from_cam` is the camera pose.
- Robot frame: robot base, metres, z up; the table top is the plane z = 0.
- Pixel (col, row) has its centre at integer coordinates; K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
  The ray of a pixel is K^-1 [col, row, 1], whose z is 1, so a hit's ray parameter IS its depth.
- Quaternions are xyzw (scalar last).
- state / action rows are end-effector [x, y, z, qx, qy, qz, qw, gripper] in the robot frame,
  gripper 1.0 = open, 0.0 = closed.

Importable API (reused by benchmarks): make_scene(rng, base=None, T=8),
render(scene, K, cam_from_robot, W, H) -> (rgb, depth), expert_chunk(scene, state, T), scaled_k.
"""
import argparse
import json
import os
import re

import numpy as np
from PIL import Image

# "front": a real calibrated camera (OC-VLA++ paper), robot_from_cam. The paper's quaternion has
# norm 1.0021 (rounded to 5 decimals), beyond the dataset format's 1e-3 tolerance, so it is
# normalised everywhere, and cameras.json gets the normalised value (8 decimals).
FRONT_T = [1.14104, 0.64038, 0.87200]
FRONT_Q = [0.41022, 0.81228, -0.39164, -0.15088]
FRONT_Q_UNIT = [round(float(x), 8) for x in np.array(FRONT_Q) / np.linalg.norm(FRONT_Q)]
BASE_W, BASE_H, BASE_F, OVERRIDE_F = 96, 72, 90.0, 99.0  # fixture size, focal, override focal
PALETTE = {"red": (200, 40, 35), "green": (40, 165, 60), "blue": (45, 75, 210),
           "yellow": (230, 195, 40)}
LIGHT = np.array([0.4, 0.3, 1.0]) / np.linalg.norm([0.4, 0.3, 1.0])  # towards the light
WALL_DIST = 1.0       # back wall, metres behind the workspace centre as seen from "front"
PREGRASP_DZ = 0.10    # pre-grasp point is this far above the grasp point
EPS = 1e-9


def quat_to_rot(q):
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_pose(rot, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return m


def camera_poses():
    """Returns (robot_from_cam of 'front', cam_from_robot of 'side', workspace centre, wall normal).

    The workspace centre is where the front camera's optical axis (+z) meets z = 0. 'side' sits
    1 m from it, 90 degrees around the vertical from 'front', and looks straight at it."""
    front = make_pose(quat_to_rot(FRONT_Q), FRONT_T)
    axis, c = front[:3, 2], front[:3, 3]
    ws = c - c[2] / axis[2] * axis
    to_front = np.array([c[0] - ws[0], c[1] - ws[1], 0.0])
    to_front /= np.linalg.norm(to_front)            # horizontal; also the back wall's normal
    perp = np.array([to_front[1], -to_front[0], 0.0])
    centre = ws + 0.8 * perp + np.array([0.0, 0.0, 0.6])  # |centre - ws| = 1.0 m
    z = (ws - centre) / np.linalg.norm(ws - centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    robot_from_side = make_pose(np.stack([x, np.cross(z, x), z], 1), centre)
    side = np.round(np.linalg.inv(robot_from_side), 10) + 0.0  # rendered with exactly what is written
    return front, side, ws, to_front


FRONT_ROBOT_FROM_CAM, SIDE_CAM_FROM_ROBOT, WORKSPACE, WALL_N = camera_poses()


def down_quat(yaw):
    """Gripper pointing down (tool z = -robot z): Rz(yaw) * Rx(pi), xyzw."""
    return np.array([np.cos(yaw / 2), np.sin(yaw / 2), 0.0, 0.0])


def make_scene(rng, base=None, T=8):
    """Random blocks around WORKSPACE, a target, a start pose and the expert's speed (the first
    T-step chunk from the start pose ends exactly at the grasp point).

    With `base` (a scene from make_scene) the same blocks are jittered by up to 3 cm."""
    if base is None:
        n = int(rng.integers(3, 5))
        names = [str(s) for s in rng.permutation(list(PALETTE))[:n]]
        sizes = np.round(rng.uniform(0.04, 0.06, (n, 3)), 4)
        anchor, spread, gap = WORKSPACE[:2], 0.14, 0.10
    else:
        names = [b["name"] for b in base["blocks"]]
        sizes = np.array([b["size"] for b in base["blocks"]])
        anchor = np.array([b["centre"][:2] for b in base["blocks"]])
        n, spread, gap = len(names), 0.03, 0.08
    for _ in range(10000):  # rejection sampling: Chebyshev gap keeps axis-aligned boxes apart
        xy = anchor + rng.uniform(-spread, spread, (n, 2))
        cheb = np.abs(xy[:, None] - xy[None]).max(-1) + np.eye(n)
        if cheb.min() >= gap:
            break
    xy = np.round(xy, 4)
    blocks = [{"name": nm, "colour": list(PALETTE[nm]),
               "centre": [float(xy[i, 0]), float(xy[i, 1]), float(sizes[i, 2] / 2)],
               "size": [float(s) for s in sizes[i]]} for i, nm in enumerate(names)]
    target = int(rng.integers(n))
    c = blocks[target]["centre"]
    grasp = np.array([c[0], c[1], 2 * c[2]])                   # top centre of the target
    ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.12, 0.25)
    start = np.concatenate([grasp[:2] + dist * np.array([np.cos(ang), np.sin(ang)]),
                            [rng.uniform(0.25, 0.35)], down_quat(rng.uniform(-np.pi / 4, np.pi / 4)),
                            [1.0]]).round(6) + 0.0
    scene = {"blocks": blocks, "target": names[target], "grasp": grasp.tolist(),
             "pregrasp": np.round(grasp + [0, 0, PREGRASP_DZ], 6).tolist(),
             "grasp_quat": down_quat(0.0).tolist(), "start_state": start.tolist()}
    scene["step"] = _path(scene, start[:3])[2] / T  # metres per control step
    return scene


def _path(scene, p):
    """Remaining path p -> pre-grasp -> grasp (straight down once above the target)."""
    g, pre = np.array(scene["grasp"]), np.array(scene["pregrasp"])
    if np.linalg.norm(p[:2] - g[:2]) < 1e-4 and p[2] <= pre[2] + 1e-9:
        pre = p  # already descending
    l1, l2 = np.linalg.norm(pre - p), np.linalg.norm(g - pre)
    return pre, l1, l1 + l2


def slerp(q0, q1, f):
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 1 - 1e-12:
        return q1
    th = np.arccos(d)
    return (np.sin((1 - f) * th) * q0 + np.sin(f * th) * q1) / np.sin(th)


def expert_chunk(scene, state, T=8):
    """Next T absolute targets (T x 8) from `state`: `scene['step']` metres per step along the
    path to the grasp point, orientation slerped to the downward grasp quaternion in proportion,
    gripper open until the grasp point is reached, then closed, holding that pose."""
    p, q, g = np.asarray(state[:3], float), np.asarray(state[3:7], float), np.array(scene["grasp"])
    pre, l1, total = _path(scene, p)
    out = []
    for i in range(1, T + 1):
        s = min(scene["step"] * i, total)
        if s <= l1:
            pos = p + (pre - p) * (s / l1 if l1 > 0 else 0.0)
        else:
            pos = pre + (g - pre) * ((s - l1) / (total - l1))
        done = s >= total - 1e-6
        quat = slerp(q, np.array(scene["grasp_quat"]), s / total if total > 0 else 1.0)
        out.append(np.concatenate([pos, quat, [0.0 if done or state[7] == 0 else 1.0]]))
    return np.round(np.array(out), 6) + 0.0  # + 0.0 turns -0.0 into 0.0


def _lambert(normal):
    return 0.35 + 0.65 * np.clip(np.asarray(normal) @ LIGHT, 0, None)  # ambient + diffuse


def _box_pixels(lo, hi, cam_from_robot, K, W, H):
    """Flat indices of the pixels whose rays can hit box [lo, hi]: the rectangle around its
    projected corners (all pixels if a corner is not in front of the camera)."""
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1)
    pc = cam_from_robot[:3, :3] @ corners + cam_from_robot[:3, 3:]
    if (pc[2] <= EPS).any():
        return np.arange(W * H)
    uv = (K @ pc)[:2] / pc[2]
    c0, r0 = np.maximum(np.floor(uv.min(1)).astype(int) - 1, 0)
    c1, r1 = np.minimum(np.ceil(uv.max(1)).astype(int) + 1, [W - 1, H - 1])
    return (np.arange(r0, r1 + 1)[:, None] * W + np.arange(c0, c1 + 1)).ravel()


def render(scene, K, cam_from_robot, W, H, labels=False):
    """Ray-casts the scene. Returns rgb uint8 HxWx3 and depth float32 HxW (metres, camera z,
    0 where nothing is hit); with labels=True also int HxW (0 table, 1 wall, 2+i block i, -1 none)."""
    K, m = np.asarray(K, float), np.asarray(cam_from_robot, float)
    rot, o = m[:3, :3], -m[:3, :3].T @ m[:3, 3]       # camera centre in the robot frame
    col, row = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    y = (row.ravel() - K[1, 2]) / K[1, 1]
    x = (col.ravel() - K[0, 2] - K[0, 1] * y) / K[0, 0]
    d = rot.T @ np.stack([x, y, np.ones_like(x)])    # 3 x n: K^-1 [col,row,1] in the robot frame
    n = W * H
    best, lab, shade = np.full(n, np.inf), np.full(n, -1), np.zeros(n)
    planes = [(np.array([0.0, 0.0, 1.0]), 0.0), (WALL_N, WALL_N @ WORKSPACE - WALL_DIST)]
    for i, (pn, pc) in enumerate(planes):           # table z = 0, back wall
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (pc - pn @ o) / (pn @ d)
        upd = (t > EPS) & (t < best)
        best[upd], lab[upd], shade[upd] = t[upd], i, _lambert(pn)
    for i, b in enumerate(scene["blocks"]):      # slab test per axis-aligned box
        lo = np.array(b["centre"]) - np.array(b["size"]) / 2
        hi = lo + b["size"]
        idx = _box_pixels(lo, hi, m, K, W, H)
        di = d[:, idx]
        ds = np.where(np.abs(di) < 1e-12, 1e-12, di)
        t1, t2 = (lo[:, None] - o[:, None]) / ds, (hi[:, None] - o[:, None]) / ds
        tmin = np.minimum(t1, t2)
        tn, tf = tmin.max(0), np.maximum(t1, t2).min(0)
        upd = (tn <= tf) & (tn > EPS) & (tn < best[idx])
        ax = np.where(tn == tmin[0], 0, np.where(tn == tmin[1], 1, 2))[upd]
        j = idx[upd]                               # entered through face -sign(d[ax]) e_ax
        best[j], lab[j] = tn[upd], 2 + i
        shade[j] = _lambert(np.eye(3)[ax] * -np.sign(d[ax, j])[:, None])
    hit = lab >= 0
    p = o[:, None] + np.where(hit, best, 0.0) * d
    # Colour: evaluate each texture everywhere (cheaper than masked indexing), then select.
    chk = (np.floor(p[0] / 0.15) + np.floor(p[1] / 0.15)) % 2   # table: 15 cm wood checker
    grain = 0.92 + 0.08 * np.sin(13 * p[0] + 4 * np.sin(7 * p[1]))
    table = np.where(chk > 0, [[200], [160], [110]], [[130], [95], [60]]) * grain
    u = np.array([-WALL_N[1], WALL_N[0], 0.0]) @ p                # wall: 20 cm grey-blue tiles
    chk = (np.floor(u / 0.2) + np.floor(p[2] / 0.2)) % 2
    wall = np.where(chk > 0, [[175], [185], [200]], [[120], [130], [150]])
    palette = np.array([[0, 0, 0]] + [b["colour"] for b in scene["blocks"]], float).T
    base = np.where(lab == 0, table, np.where(lab == 1, wall, palette[:, np.maximum(lab - 1, 0)]))
    rgb = np.clip(np.round(base * shade), 0, 255).astype(np.uint8).T
    depth = np.where(hit, best, 0.0).astype(np.float32)
    out = (rgb.reshape(H, W, 3), depth.reshape(H, W))
    return out + (lab.reshape(H, W),) if labels else out


def scaled_k(f, W, H):
    """K for a W x H render of the 96x72 base camera (CONVENTIONS.md resize rule)."""
    sx, sy = W / BASE_W, H / BASE_H
    return [[f * sx, 0.0, (47.5 + 0.5) * sx - 0.5], [0.0, f * sy, (35.5 + 0.5) * sy - 0.5],
            [0.0, 0.0, 1.0]]


def dump_json(obj, path):
    """Indented JSON with innermost lists (vectors, matrix rows) kept on one line."""
    text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]",
                  json.dumps(obj, indent=2))
    with open(path, "w") as f:
        f.write(text + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "fixtures",
                                                  "tabletop"))
    for name, default in (("frames", 6), ("episodes", 2), ("width", BASE_W), ("height", BASE_H),
                          ("seed", 3), ("chunk", 8)):  # --chunk: action chunk length T
        ap.add_argument(f"--{name}", type=int, default=default)
    ap.add_argument("--jpeg-every", type=int, default=6, help="frame i is JPEG if (i+1)%%K==0")
    ap.add_argument("--npy-every", type=int, default=4, help="depth of frame i is .npy if (i+1)%%K==0")
    a = ap.parse_args()
    W, H = a.width, a.height
    for sub in ("rgb", "depth"):
        os.makedirs(os.path.join(a.out, sub), exist_ok=True)
    k, k_override = scaled_k(BASE_F, W, H), scaled_k(OVERRIDE_F, W, H)
    cams = {"front": {"width": W, "height": H, "K": k, "depth_scale": 0.001,
                      "robot_from_cam": {"translation": FRONT_T, "quaternion_xyzw": FRONT_Q_UNIT}},
            "side": {"width": W, "height": H, "K": k, "depth_scale": 0.0005,
                     "cam_from_robot": SIDE_CAM_FROM_ROBOT.tolist()}}
    cam_from_robot = {"front": np.linalg.inv(FRONT_ROBOT_FROM_CAM), "side": SIDE_CAM_FROM_ROBOT}
    dump_json(cams, os.path.join(a.out, "cameras.json"))
    truth = {"workspace_centre": WORKSPACE.tolist(), "table": "plane z=0, 15 cm checker",
             "wall": {"normal": WALL_N.tolist(), "offset": float(WALL_N @ WORKSPACE - WALL_DIST)},
             "cameras": {}, "episodes": {}}
    for name, m in cam_from_robot.items():  # pose, and where the optical axis meets z = 0
        r2c = np.linalg.inv(m)
        hit = r2c[:3, 3] - r2c[2, 3] / r2c[2, 2] * r2c[:3, 2]
        truth["cameras"][name] = {"robot_from_cam": np.round(r2c, 10).tolist(),
                                  "axis_hits_table_at": np.round(hit, 6).tolist(),
                                  "distance_to_hit": round(float(np.linalg.norm(hit - r2c[:3, 3])), 6)}
    lines, i, base = [], 0, None
    for e in range(a.episodes):
        scene = make_scene(np.random.default_rng([a.seed, e]), base, a.chunk)
        base = base or scene
        ep, state = f"ep{e}", np.array(scene["start_state"])
        truth["episodes"][ep] = scene
        for t in range(a.frames // a.episodes + (e < a.frames % a.episodes)):
            chunk = expert_chunk(scene, state, a.chunk)
            fid, stem = f"{ep}/{t:03d}", f"{ep}_{t:03d}"
            # even episodes: front; odd: side, except step 1 = front with a per-frame K override
            cam = "front" if e % 2 == 0 or t % 3 == 1 else "side"
            kf = k_override if e % 2 == 1 and cam == "front" else k
            rgb, depth = render(scene, kf, cam_from_robot[cam], W, H)
            jpg = a.jpeg_every > 0 and (i + 1) % a.jpeg_every == 0
            npy = a.npy_every > 0 and (i + 1) % a.npy_every == 0
            img_rel, dep_rel = f"rgb/{stem}." + ("jpg" if jpg else "png"), f"depth/{stem}." + (
                "npy" if npy else "png")
            im = Image.fromarray(rgb)
            if jpg:
                im.save(os.path.join(a.out, img_rel), "JPEG", quality=95, subsampling=0)
            else:
                im.save(os.path.join(a.out, img_rel), "PNG", compress_level=6)
            if npy:
                np.save(os.path.join(a.out, dep_rel), depth)
            else:  # 16-bit depth units = metres / depth_scale, rounded; 0 = missing
                units = np.clip(np.round(depth / cams[cam]["depth_scale"]), 0, 65535)
                Image.fromarray(units.astype(np.uint16)).save(os.path.join(a.out, dep_rel), "PNG",
                                                              compress_level=6)
            rec = {"id": fid, "episode": ep, "camera": cam, "image": img_rel, "depth": dep_rel}
            if kf is not k:
                rec["K"] = kf
            rec.update({"instruction": f"pick up the {scene['target']} block",
                        "state": state.tolist(), "actions": chunk.tolist()})
            lines.append(json.dumps(rec))
            state, i = chunk[0], i + 1
    with open(os.path.join(a.out, "frames.jsonl"), "w") as f:
        f.write("\n".join(lines) + "\n")
    dump_json(truth, os.path.join(a.out, "scene.json"))


if __name__ == "__main__":
    main()
