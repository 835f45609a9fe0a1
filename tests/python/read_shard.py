"""Reads shard-00000 of the bank in ./bank with the `safetensors` package (numpy) and checks
tensor names, dtypes, shapes and `__metadata__` against the viewbank/1 format (docs/FORMAT.md).

Run by tests/python_reader.rs (with the project's .venv Python, from a directory holding
`bank/`). The first part is the snippet shown in docs/FORMAT.md, kept identical by that test.
On success the last line of stdout is a JSON summary (names, dtypes, shapes, ids, config).
"""

# --- snippet of docs/FORMAT.md ---
import json
from safetensors import safe_open
from safetensors.numpy import load_file

path = "bank/shard-00000.safetensors"
tensors = load_file(path)
views = tensors["views"]              # uint8 [f, K, H, W, 3]
masks = tensors["masks"]              # bool  [f, K, H, W]
cam_k_from_robot = tensors["cam_k_from_robot"]  # float64 [f, K, 4, 4]
with safe_open(path, framework="np") as f:
    meta = f.metadata()
frame_ids = json.loads(meta["frame_ids"])
config = json.loads(meta["config"])
print(len(frame_ids), views.shape, config["max_translation_m"])
# --- end of snippet ---

import numpy as np

DTYPES = {
    "source_image": np.uint8,
    "views": np.uint8,
    "masks": np.bool_,
    "coverage": np.float32,
    "cam_k_from_cam": np.float64,
    "cam_k_from_robot": np.float64,
    "cam_from_robot": np.float64,
    "intrinsics": np.float64,
    "frame_index": np.int64,
    "actions": np.float32,
    "state": np.float32,
    "action_valid": np.bool_,
}
OPTIONAL = {"actions", "state", "action_valid"}

names = set(tensors)
assert DTYPES.keys() - OPTIONAL <= names <= DTYPES.keys(), sorted(names)
for name, array in tensors.items():
    assert array.dtype == DTYPES[name], (name, array.dtype)

assert meta["format"] == "viewbank/1", meta["format"]
assert isinstance(frame_ids, list) and all(isinstance(i, str) for i in frame_ids), frame_ids
assert isinstance(config, dict) and config["format"] == "viewbank/1", config
f, k = len(frame_ids), config["views"]
h, w = tensors["source_image"].shape[1:3]
if config["resize"] is not None:
    assert [w, h] == config["resize"], (w, h, config["resize"])
expected_shapes = {
    "source_image": (f, h, w, 3),
    "views": (f, k, h, w, 3),
    "masks": (f, k, h, w),
    "coverage": (f, k),
    "cam_k_from_cam": (f, k, 4, 4),
    "cam_k_from_robot": (f, k, 4, 4),
    "cam_from_robot": (f, 4, 4),
    "intrinsics": (f, 3, 3),
    "frame_index": (f,),
}
for name, shape in expected_shapes.items():
    assert tensors[name].shape == shape, (name, tensors[name].shape, shape)
if "actions" in tensors:
    assert tensors["actions"].ndim == 3 and tensors["actions"].shape[0] == f
if "state" in tensors:
    assert tensors["state"].ndim == 2 and tensors["state"].shape[0] == f
for key in ("episodes", "instructions"):
    if key in meta:
        assert len(json.loads(meta[key])) == f, key

# A few invariants, recomputed with numpy.
frame_index = tensors["frame_index"]
assert np.all(np.diff(frame_index) > 0), frame_index
coverage = tensors["coverage"]
assert np.array_equal(coverage, (masks.sum(axis=(2, 3)) / (h * w)).astype(np.float32))
assert np.all(coverage >= np.float32(config["min_coverage"]))
assert not views[~masks].any(), "invalid pixels must be black"
composed = tensors["cam_k_from_cam"] @ tensors["cam_from_robot"][:, None]
assert np.allclose(composed, cam_k_from_robot, rtol=0, atol=1e-12)

print(json.dumps({
    "tensors": {n: [str(a.dtype), list(a.shape)] for n, a in sorted(tensors.items())},
    "frame_ids": frame_ids,
    "frame_index": frame_index.tolist(),
    "config": config,
    "metadata_keys": sorted(meta),
}))
