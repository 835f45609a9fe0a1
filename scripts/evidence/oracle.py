#!/usr/bin/env python3
"""The oracle views of the camera-displacement benchmark (issue #26, scripts/evidence/run.sh).

For every frame of a training bank made from make_data.py's `train` dataset, and for every view
k, renders the frame's scene exactly (make_fixtures.render, the ray caster that drew the dataset
itself) from the view's camera `cam_k_from_robot` — the bank's own sampled perturbation — with
the dataset's intrinsics at the dataset's size, and writes it as OUT/<frame id>/view-<k>.png,
the layout `viewbank replace-views` reads. replace-views then resizes each image to the bank's
size with the filter `generate --resize` applied to the source images, so an oracle view and an
original view differ only in the camera pose: no holes, no cracks, no black borders.

    .venv/bin/python scripts/evidence/oracle.py --data DATA --bank BANK --out VIEWS
    viewbank replace-views BANK --from VIEWS --out ORACLE_BANK

The scenes are redrawn from data.json's settings with make_data.scenes (deterministic from the
seed), and checked against the dataset: each frame's re-rendered original must equal its
rgb/<id>.png byte for byte, or the script stops (exit 1) naming the frame.
"""
import argparse
import json
import os
import sys

import numpy as np
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, ".."))
import make_data as md  # noqa: E402
import make_fixtures as mf  # noqa: E402
from viewbank import Bank  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="make_data.py's output (holds data.json, train/)")
    ap.add_argument("--bank", required=True, help="a bank generated from DATA/train")
    ap.add_argument("--out", required=True, help="directory for OUT/<frame id>/view-<k>.png")
    a = ap.parse_args()
    with open(os.path.join(a.data, "data.json")) as f:
        info = json.load(f)
    w, h, k_mat = info["width"], info["height"], info["K"]
    cams = [np.linalg.inv(md.robot_from_cam(k)) for k in range(len(md.POSITIONS))]
    scenes, _ = md.scenes(info["seed"], "train", info["train_scenes"], info["chunk"], k_mat, cams,
                          w, h, info["min_target_px"], info["robot_drawn"])
    bank = Bank(a.bank)
    train_dir = os.path.join(a.data, "train")
    written = 0
    for i in range(len(bank)):
        fid = bank.frame_id(i)
        if not fid.startswith("train"):
            sys.exit(f"oracle.py: frame {fid} of {a.bank} is not a make_data.py training frame")
        scene = scenes[int(fid[len("train"):])]
        rgb0, _ = mf.render(scene, k_mat, cams[0], w, h)
        with Image.open(os.path.join(train_dir, "rgb", fid + ".png")) as im:
            if not np.array_equal(np.asarray(im.convert("RGB")), rgb0):
                sys.exit(f"oracle.py: frame {fid}: the redrawn scene does not reproduce "
                         f"{train_dir}/rgb/{fid}.png (data.json and make_data.py disagree)")
        os.makedirs(os.path.join(a.out, fid), exist_ok=True)
        for k, cam_k_from_robot in enumerate(bank.cam_k_from_robot(i)):
            rgb, _ = mf.render(scene, k_mat, cam_k_from_robot, w, h)
            Image.fromarray(rgb).save(os.path.join(a.out, fid, f"view-{k}.png"), "PNG",
                                      compress_level=1)
            written += 1
    print(f"oracle.py: wrote {written} views of {len(bank)} frames to {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
