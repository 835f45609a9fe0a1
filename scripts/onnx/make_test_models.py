#!/usr/bin/env python3
"""Build tiny ONNX stand-ins for MoGe-2 for viewbank's tests.

Every "MoGe-like" model has exactly the MoGe-2 ONNX contract
(microsoft/MoGe docs/onnx.md, ``torch.onnx.export`` of ``MoGeModel.forward``)::

    inputs : image        float32 [B, 3, H, W]   (B, H, W dynamic)
             num_tokens   int64   []             (scalar)
    outputs: points       float32 [B, H, W, 3]   affine-invariant point map
             normal       float32 [B, H, W, 3]
             mask         float32 [B, H, W]      probability, valid iff > 0.5
             metric_scale float32 [B]

The image *values* are ignored by all models here (only its shape is used);
``num_tokens`` is consumed (multiplied by 0) so it is a required input.

Encoding of metric geometry (see moge_reference.py): a model that wants the
solver to recover metric points (X, Y, Z) outputs::

    points = (X, Y, Z - shift0) / scale0,     metric_scale = scale0

so that with shift = shift0/scale0 (what the MoGe shift solve finds)
depth = (points.z + shift) * metric_scale = Z and x*metric_scale = X.

Models (default output directory fixtures/models/)
--------------------------------------------------
plane.onnx -- analytic tilted plane, any H x W, any B. With, in float64::

    fx = fy = F_REL * W           (F_REL = 0.9)      cx = (W-1)/2, cy = (H-1)/2
    xh(col) = (col - cx) / fx     yh(row) = (row - cy) / fy
    Z(row, col) = Z0 / (1 + TILT_Y*yh + TILT_X*xh)   (Z0 = 2.0, TILT_Y = 0.3, TILT_X = 0.1)
    X = xh * Z,  Y = yh * Z                          (OpenCV camera: x right, y down, z fwd)
    points = (X, Y, Z - SHIFT0) / SCALE0             (SHIFT0 = 0.8 m, SCALE0 = 2.5)
    metric_scale = SCALE0
    mask = MASK_IN (0.75) where 1 <= col <= W-2 and 1 <= row <= H-2, else MASK_BORDER (0.25)
    normal = -(TILT_X, TILT_Y, 1) / |(TILT_X, TILT_Y, 1)|   (constant, faces the camera)

  This is the plane TILT_X*X + TILT_Y*Y + Z = Z0. Because cx, cy are the image
  centre and fx == fy, MoGe's focal = 2*fx/sqrt(W^2+H^2) = 1.8*W/sqrt(W^2+H^2)
  reproduces it exactly: the shift solve returns SHIFT0/SCALE0 = 0.32 and the
  metric depth is Z. (Needs 1 + TILT_Y*yh + TILT_X*xh > 0 everywhere, true
  unless H/W > ~5.) The graph computes in float32, so expect ~1e-6 relative
  differences from the float64 formulas.

slow_plane.onnx -- plane.onnx plus a dead-weight compute chain whose result
  is multiplied by 0 and added to metric_scale: per batch element
  M0 = mean(image[b]) * A, M_{k+1} = tanh(M_k @ A), k < MATMUL_CHAIN, A is
  N x N (generated in-graph from Sin(Range), so the file stays small).
  Cost ~ 2*N^3*MATMUL_CHAIN FLOPs per batch element (independent of H x W).
  Defaults N=512, chain=32 (~8.6 GFLOP; ~85 ms on one core of the dev box); `--check` prints the measured
  single-thread time per frame at 640x480. Outputs identical to plane.onnx.

no_metric_scale.onnx -- MoGe-1-like: outputs only points, mask (plane values).
missing_mask.onnx     -- outputs points, normal, metric_scale (no mask).
not_moge.onnx         -- input ``input`` [B,3,H,W] -> output ``logits`` [B,10].

Export flavours (the same graphs, other metadata; see ``fixed_shape_export`` and
``fp16_boundary_export``)::

plane_fixed_48x36.onnx -- plane.onnx as a TensorRT-style fixed-shape export:
  image float32 [1, 3, 36, 48], outputs [1, 36, 48, 3] / [1, 36, 48] / [1], and
  NO num_tokens input (it is a constant initializer, TOKENS_FIXED = 1200, so the
  token count is fixed by the export). Values = plane.onnx at 48 x 36. Any other
  input shape is refused by onnxruntime's shape check.
plane_fp16.onnx -- plane.onnx with a float16 boundary: image float16
  [B, 3, H, W] (Cast to float32 inside), every output Cast to float16. Values =
  plane.onnx rounded to float16 (about 5e-4 relative), any H x W, any B.
baked_tabletop_ep0_000_fp16.onnx -- baked_tabletop_ep0_000.onnx with the same
  float16 boundary (still only its baked 96 x 72 runs).

baked_*.onnx (``--bake-depth``) -- ignores the image and outputs a point map
  baked from a depth map ((H,W) .npy in metres, or 16-bit PNG x --depth-scale)
  and the TRUE pinhole K::

    X = (col - cx)/fx * Z,  Y = (row - cy)/fy * Z
    points = (X, Y, Z - shift0) / scale0,  metric_scale = scale0
    mask = 1.0 where Z is finite and > 0, else 0.0 (there Z is replaced by the
           median valid depth so the outputs stay finite)
    normal = (0, 0, -1) everywhere

  Only a B x 3 x H x W input with the baked H, W runs (otherwise the internal
  Expand fails at run time). Caveat: MoGe (and the Rust solver) assume
  x/z = u/focal with a *centred* principal point and fx == fy. If the K given
  has cx == (W-1)/2, cy == (H-1)/2 and fx == fy, the baked map is exactly
  consistent and the solve recovers shift0/scale0 and Z exactly; otherwise
  the solved shift (and depth) is only approximately right.
  A JSON sidecar (same stem) records K, shift0, scale0, size and the depth file.

Usage
-----
    .venv/bin/python scripts/onnx/make_test_models.py            # build all + check
    .venv/bin/python scripts/onnx/make_test_models.py --check-only
    .venv/bin/python scripts/onnx/make_test_models.py \
        --bake-depth depth.npy --K fx,fy,cx,cy --shift0 0.5 --scale0 1.7 \
        --out fixtures/models/baked_tabletop_x.onnx
    # 16-bit PNG depth (units * depth_scale = metres):
    .venv/bin/python scripts/onnx/make_test_models.py \
        --bake-depth fixtures/tabletop/depth/ep0_000.png --depth-scale 0.001 \
        --K 90,90,47.5,35.5 --shift0 0.4 --scale0 1.3 --out fixtures/models/baked_tabletop_ep0_000.onnx
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))
import moge_reference as ref  # noqa: E402

OPSET = 17
IR_VERSION = 8

# plane.onnx constants (see module docstring)
F_REL = 0.9
Z0 = 2.0
TILT_Y = 0.3
TILT_X = 0.1
SHIFT0 = 0.8
SCALE0 = 2.5
MASK_IN = 0.75
MASK_BORDER = 0.25
MATMUL_N = 512
MATMUL_CHAIN = 32
# plane_fixed_48x36.onnx: the fixed input size (W, H) and the baked-in token count
FIXED_W, FIXED_H = 48, 36
TOKENS_FIXED = 1200

# (output name, depth file under fixtures/tabletop, depth_scale for PNG, shift0, scale0)
TABLETOP_BAKES = [
    ("baked_tabletop_ep0_000.onnx", "depth/ep0_000.png", 0.001, 0.4, 1.3),   # front camera
    ("baked_tabletop_ep1_000.onnx", "depth/ep1_000.npy", None, -0.2, 0.7),  # side camera, negative shift
]

# the bake that also gets a float16-boundary twin (*_fp16.onnx, same sidecar)
FP16_BAKE = "baked_tabletop_ep0_000.onnx"

F = TensorProto.FLOAT
F16 = TensorProto.FLOAT16
I64 = TensorProto.INT64


class Graph:
    """Minimal helper around onnx.helper for building a graph node by node."""

    def __init__(self, name: str):
        self.name = name
        self.nodes, self.inits, self.inputs, self.outputs = [], [], [], []
        self._n = 0

    def _fresh(self, hint: str) -> str:
        self._n += 1
        return f"{hint}_{self._n}"

    def const(self, value, dtype=np.float32, hint="c") -> str:
        name = self._fresh(hint)
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, out: str | None = None, **attrs) -> str:
        out = out or self._fresh(op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=self._fresh("n_" + op_type), **attrs))
        return out

    def model(self, doc: str, meta: dict) -> onnx.ModelProto:
        g = helper.make_graph(self.nodes, self.name, self.inputs, self.outputs, self.inits)
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="viewbank-test-models",
                              doc_string=doc)
        m.ir_version = IR_VERSION
        helper.set_model_props(m, {k: str(v) for k, v in meta.items()})
        onnx.checker.check_model(m, full_check=True)
        return m


def moge_inputs(g: Graph):
    g.inputs.append(helper.make_tensor_value_info("image", F, ["batch_size", 3, "height", "width"]))
    g.inputs.append(helper.make_tensor_value_info("num_tokens", I64, []))


def declare_outputs(g: Graph, names):
    spec = {
        "points": (F, ["batch_size", "height", "width", 3]),
        "normal": (F, ["batch_size", "height", "width", 3]),
        "mask": (F, ["batch_size", "height", "width"]),
        "metric_scale": (F, ["batch_size"]),
    }
    for n in names:
        g.outputs.append(helper.make_tensor_value_info(n, *spec[n]))


def image_dims(g: Graph):
    """Returns (B[1], H[1], W[1]) int64 1-D tensors and (Hs, Ws) int64 scalars."""
    shp = g.op("Shape", "image")
    s = lambda a, b: g.op("Slice", shp, g.const([a], np.int64), g.const([b], np.int64))  # noqa: E731
    B, H, W = s(0, 1), s(2, 3), s(3, 4)
    ax0 = g.const([0], np.int64)
    return B, H, W, g.op("Squeeze", H, ax0), g.op("Squeeze", W, ax0)


def num_tokens_zero(g: Graph) -> str:
    """float32 scalar 0 * num_tokens (keeps num_tokens a consumed input)."""
    return g.op("Mul", g.op("Cast", "num_tokens", to=F), g.const(0.0))


def plane_graph(g: Graph, outputs, extra_scale_term: str | None = None):
    """Adds the analytic plane (module docstring) producing the requested outputs."""
    B, H, W, Hs, Ws = image_dims(g)
    Hf, Wf = g.op("Cast", Hs, to=F), g.op("Cast", Ws, to=F)
    one, half = g.const(1.0), g.const(0.5)
    cols = g.op("Cast", g.op("Range", g.const(0, np.int64), Ws, g.const(1, np.int64)), to=F)  # [W]
    rows = g.op("Cast", g.op("Range", g.const(0, np.int64), Hs, g.const(1, np.int64)), to=F)  # [H]
    fx = g.op("Mul", Wf, g.const(F_REL))
    cx = g.op("Mul", g.op("Sub", Wf, one), half)
    cy = g.op("Mul", g.op("Sub", Hf, one), half)
    xh = g.op("Unsqueeze", g.op("Div", g.op("Sub", cols, cx), fx), g.const([0], np.int64))  # [1,W]
    yh = g.op("Unsqueeze", g.op("Div", g.op("Sub", rows, cy), fx), g.const([1], np.int64))  # [H,1]
    denom = g.op("Add", g.op("Add", one, g.op("Mul", yh, g.const(TILT_Y))), g.op("Mul", xh, g.const(TILT_X)))
    Z = g.op("Div", g.const(Z0), denom)  # [H,W]
    sc = g.const(SCALE0)
    px = g.op("Div", g.op("Mul", xh, Z), sc)
    py = g.op("Div", g.op("Mul", yh, Z), sc)
    pz = g.op("Div", g.op("Sub", Z, g.const(SHIFT0)), sc)
    last = g.const([-1], np.int64)
    P = g.op("Concat", *[g.op("Unsqueeze", p, last) for p in (px, py, pz)], axis=-1)  # [H,W,3]
    P = g.op("Unsqueeze", P, g.const([0], np.int64))
    shape_bhw3 = g.op("Concat", B, H, W, g.const([3], np.int64), axis=0)
    shape_bhw = g.op("Concat", B, H, W, axis=0)
    if "points" in outputs:
        g.op("Expand", P, shape_bhw3, out="points")
    if "normal" in outputs:
        n = np.array([TILT_X, TILT_Y, 1.0])
        n = -n / np.linalg.norm(n)
        g.op("Expand", g.const(n), shape_bhw3, out="normal")
    if "mask" in outputs:
        two = g.const(2.0)
        cin = g.op("And", g.op("GreaterOrEqual", cols, one), g.op("LessOrEqual", cols, g.op("Sub", Wf, two)))
        rin = g.op("And", g.op("GreaterOrEqual", rows, one), g.op("LessOrEqual", rows, g.op("Sub", Hf, two)))
        inside = g.op("And", g.op("Unsqueeze", rin, g.const([1], np.int64)), g.op("Unsqueeze", cin, g.const([0], np.int64)))
        m = g.op("Where", inside, g.const(MASK_IN), g.const(MASK_BORDER))
        g.op("Expand", g.op("Unsqueeze", m, g.const([0], np.int64)), shape_bhw, out="mask")
    if "metric_scale" in outputs:
        ms = g.op("Add", g.op("Expand", g.const([SCALE0]), B), num_tokens_zero(g))
        if extra_scale_term is not None:
            ms = g.op("Add", ms, extra_scale_term)
        g.op("Identity", ms, out="metric_scale")
    declare_outputs(g, outputs)


def plane_meta(kind: str) -> dict:
    return dict(kind=kind, f_rel=F_REL, z0=Z0, tilt_x=TILT_X, tilt_y=TILT_Y, shift0=SHIFT0, scale0=SCALE0,
                mask_in=MASK_IN, mask_border=MASK_BORDER)


def build_plane(kind="plane", outputs=("points", "normal", "mask", "metric_scale")) -> onnx.ModelProto:
    g = Graph(kind)
    moge_inputs(g)
    plane_graph(g, outputs)
    if "metric_scale" not in outputs:
        # keep num_tokens a consumed (required) input: points += 0 * num_tokens
        _consume_num_tokens_into(g, "points")
    return g.model(__doc__.split("Models")[0] + f"\n\nmodel: {kind}", plane_meta(kind))


def _consume_num_tokens_into(g: Graph, out_name: str):
    """Rename output `out_name` and re-add it as out + 0*num_tokens."""
    for node in g.nodes:
        if out_name in node.output:
            node.output[list(node.output).index(out_name)] = out_name + "_pre"
    g.op("Add", out_name + "_pre", num_tokens_zero(g), out=out_name)


def build_slow_plane(n=MATMUL_N, chain=MATMUL_CHAIN) -> onnx.ModelProto:
    g = Graph("slow_plane")
    moge_inputs(g)
    # A[i, j] = sin(0.618 * (i*n + j)) / sqrt(n), built in-graph
    k = g.op("Cast", g.op("Range", g.const(0, np.int64), g.const(n * n, np.int64), g.const(1, np.int64)), to=F)
    A = g.op("Reshape", g.op("Mul", g.op("Sin", g.op("Mul", k, g.const(0.618))), g.const(1.0 / math.sqrt(n))),
             g.const([n, n], np.int64))
    mean = g.op("ReduceMean", "image", g.const([1, 2, 3], np.int64), keepdims=0) if OPSET >= 18 else \
        g.op("ReduceMean", "image", axes=[1, 2, 3], keepdims=0)  # [B]
    M = g.op("Mul", g.op("Unsqueeze", g.op("Add", mean, g.const(1.0)), g.const([1, 2], np.int64)), A)  # [B,n,n]
    for _ in range(chain):
        M = g.op("Tanh", g.op("MatMul", M, A))
    r = g.op("ReduceSum", M, g.const([1, 2], np.int64), keepdims=0)  # [B]
    dead = g.op("Mul", r, g.const(0.0))
    plane_graph(g, ("points", "normal", "mask", "metric_scale"), extra_scale_term=dead)
    meta = plane_meta("slow_plane")
    meta.update(matmul_n=n, matmul_chain=chain, flops_per_item=2 * n ** 3 * chain)
    return g.model(__doc__.split("Models")[0] + "\n\nmodel: slow_plane", meta)


def build_not_moge() -> onnx.ModelProto:
    g = Graph("not_moge")
    g.inputs.append(helper.make_tensor_value_info("input", F, ["N", 3, "H", "W"]))
    pooled = g.op("Flatten", g.op("GlobalAveragePool", "input"), axis=1)  # [N,3]
    w = np.arange(30, dtype=np.float32).reshape(3, 10) / 30.0
    g.op("MatMul", pooled, g.const(w), out="logits")
    g.outputs.append(helper.make_tensor_value_info("logits", F, ["N", 10]))
    return g.model("Not a MoGe model: a 10-way classifier head (for error tests).", dict(kind="not_moge"))


# ------------------------------------------------------------ export flavours

def _finish(m: onnx.ModelProto, name: str, flavour: str) -> onnx.ModelProto:
    m.graph.name = name
    m.doc_string += f"\n\nflavour: {flavour}"
    helper.set_model_props(m, {**{p.key: p.value for p in m.metadata_props}, "flavour": flavour})
    onnx.checker.check_model(m, full_check=True)
    return m


def fixed_shape_export(m: onnx.ModelProto, name: str, h: int, w: int) -> onnx.ModelProto:
    """`m` as a TensorRT-style export: batch 1 and H x W fixed on the image and every output,
    and no num_tokens input (it becomes a constant initializer TOKENS_FIXED)."""
    m = copy.deepcopy(m)
    g = m.graph
    dims = {"batch_size": 1, "height": h, "width": w}
    for vi in list(g.input) + list(g.output):
        for d in vi.type.tensor_type.shape.dim:
            if d.dim_param in dims:
                d.dim_value = dims[d.dim_param]  # dim_value and dim_param are a oneof
    tokens = next(i for i in g.input if i.name == "num_tokens")
    g.input.remove(tokens)
    g.initializer.append(numpy_helper.from_array(np.array(TOKENS_FIXED, np.int64), "num_tokens"))
    return _finish(m, name, f"fixed shape [1,3,{h},{w}], no num_tokens input")


def fp16_boundary_export(m: onnx.ModelProto, name: str) -> onnx.ModelProto:
    """`m` with a float16 boundary: `image` float16 (Cast to float32 first), every output
    Cast to float16 last. The values are `m`'s rounded to float16."""
    m = copy.deepcopy(m)
    g = m.graph
    outs = [o.name for o in g.output]
    for node in g.node:
        for i, x in enumerate(node.input):
            if x == "image":
                node.input[i] = "image_f32"
            elif x in outs:
                node.input[i] = x + "_f32"
        for i, x in enumerate(node.output):
            if x in outs:
                node.output[i] = x + "_f32"
    nodes = [helper.make_node("Cast", ["image"], ["image_f32"], to=F, name="cast_image_to_f32")]
    nodes += list(g.node)
    nodes += [helper.make_node("Cast", [o + "_f32"], [o], to=F16, name=f"cast_{o}_to_f16") for o in outs]
    del g.node[:]
    g.node.extend(nodes)
    for vi in g.input:
        if vi.name == "image":
            vi.type.tensor_type.elem_type = F16
    for vi in g.output:
        vi.type.tensor_type.elem_type = F16
    return _finish(m, name, "float16 image and outputs")


# --------------------------------------------------------------------- baking

def parse_K(s: str):
    vals = [float(v) for v in s.split(",")]
    if len(vals) != 4:
        raise SystemExit("--K must be fx,fy,cx,cy")
    return vals


def bake_arrays(depth: np.ndarray, K, shift0: float, scale0: float):
    """float64 reference of what the baked model outputs (single image)."""
    fx, fy, cx, cy = K
    depth = np.asarray(depth, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        raise SystemExit("depth has no valid (finite, > 0) pixel")
    Z = np.where(valid, depth, np.median(depth[valid]))
    h, w = Z.shape
    xk = (np.arange(w) - cx) / fx
    yk = (np.arange(h) - cy) / fy
    X, Y = xk[None, :] * Z, yk[:, None] * Z
    points = np.stack([X, Y, Z - shift0], -1) / scale0
    return dict(Z=Z, valid=valid, xk=xk, yk=yk, points=points, mask=valid.astype(np.float64))


def load_depth(path: Path, depth_scale: float | None = None) -> np.ndarray:
    """(H,W) float64 metres from a .npy (metres) or a 16-bit PNG times depth_scale."""
    if path.suffix.lower() == ".npy":
        return np.load(path).astype(np.float64)
    if depth_scale is None:
        raise SystemExit(f"{path}: a PNG depth needs --depth-scale")
    from PIL import Image
    raw = np.array(Image.open(path)).astype(np.float64)
    return raw * depth_scale


def build_baked(depth: np.ndarray, K, shift0: float, scale0: float, name: str) -> onnx.ModelProto:
    a = bake_arrays(depth, K, shift0, scale0)
    h, w = a["Z"].shape
    g = Graph(name)
    moge_inputs(g)
    B, H, W, _, _ = image_dims(g)
    Z = g.const(a["Z"].astype(np.float32), hint="depth")                       # [h,w]
    xk = g.const(a["xk"].astype(np.float32)[None, :], hint="xk")              # [1,w]
    yk = g.const(a["yk"].astype(np.float32)[:, None], hint="yk")              # [h,1]
    sc = g.const(scale0)
    last = g.const([-1], np.int64)
    px = g.op("Div", g.op("Mul", xk, Z), sc)
    py = g.op("Div", g.op("Mul", yk, Z), sc)
    pz = g.op("Div", g.op("Sub", Z, g.const(shift0)), sc)
    P = g.op("Concat", *[g.op("Unsqueeze", p, last) for p in (px, py, pz)], axis=-1)
    P = g.op("Unsqueeze", P, g.const([0], np.int64))
    # Expand to the *input's* B,H,W: fails at run time unless H,W == baked size
    shape_bhw3 = g.op("Concat", B, H, W, g.const([3], np.int64), axis=0)
    shape_bhw = g.op("Concat", B, H, W, axis=0)
    g.op("Expand", P, shape_bhw3, out="points")
    g.op("Expand", g.const([0.0, 0.0, -1.0]), shape_bhw3, out="normal")
    m = g.op("Cast", g.const(a["valid"].astype(np.uint8)[None], np.uint8, hint="valid"), to=F)
    g.op("Expand", m, shape_bhw, out="mask")
    g.op("Add", g.op("Expand", g.const([scale0]), B), num_tokens_zero(g), out="metric_scale")
    declare_outputs(g, ("points", "normal", "mask", "metric_scale"))
    fx, fy, cx, cy = K
    meta = dict(kind="baked", width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy, shift0=shift0, scale0=scale0)
    doc = ("Baked point map (image values ignored). points = ((col-cx)/fx*Z, (row-cy)/fy*Z, Z-shift0)/scale0; "
           f"metric_scale = scale0. Size {w}x{h}. " + json.dumps(meta))
    return g.model(doc, meta)


def synthetic_tabletop(w=160, h=120):
    """A synthetic 'tabletop' depth (metres) + centred K: a tilted table plane,
    a box on it and a 6x4 hole of invalid (0) depth."""
    fx = fy = 150.0
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xh, yh = (cols - cx) / fx, (rows - cy) / fy
    # table plane 0.6*Y + Z = 1.2 (camera looking down onto it)
    Z = 1.2 / (1.0 + 0.6 * yh)
    box = (np.abs(xh - 0.1) < 0.12) & (np.abs(yh - 0.05) < 0.10)
    Z = np.where(box, Z - 0.15, Z)
    Z[10:14, 20:26] = 0.0
    return Z, (fx, fy, cx, cy)


def write_baked(depth, K, shift0, scale0, out: Path, depth_src: str | None = None, depth_scale=None):
    out.parent.mkdir(parents=True, exist_ok=True)
    m = build_baked(depth, K, shift0, scale0, out.stem)
    onnx.save(m, str(out))
    side = dict(width=int(depth.shape[1]), height=int(depth.shape[0]), K=dict(zip(("fx", "fy", "cx", "cy"), K)),
                shift0=shift0, scale0=scale0, depth=depth_src, depth_scale=depth_scale,
                centred=bool(abs(K[2] - (depth.shape[1] - 1) / 2) < 1e-9 and abs(K[3] - (depth.shape[0] - 1) / 2) < 1e-9
                             and K[0] == K[1]))
    out.with_suffix(".json").write_text(json.dumps(side, indent=2) + "\n")
    print(f"wrote {out} ({out.stat().st_size} bytes) + {out.with_suffix('.json').name}")
    return m


# ------------------------------------------------------------------- checking

def plane_reference(h: int, w: int):
    """float64 ground truth of plane.onnx for an H x W image (single image)."""
    fx = F_REL * w
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    xh = (np.arange(w) - cx) / fx
    yh = (np.arange(h) - cy) / fx
    Z = Z0 / (1.0 + TILT_Y * yh[:, None] + TILT_X * xh[None, :])
    X, Y = xh[None, :] * Z, yh[:, None] * Z
    pts = np.stack([X, Y, Z - SHIFT0], -1) / SCALE0
    mask = np.full((h, w), MASK_BORDER)
    if h > 2 and w > 2:
        mask[1:h - 1, 1:w - 1] = MASK_IN
    n = -np.array([TILT_X, TILT_Y, 1.0]) / np.linalg.norm([TILT_X, TILT_Y, 1.0])
    return dict(Z=Z, points=pts, mask=mask, normal=n, fx=fx)


def session(path: Path, threads=1, quiet=False):
    import onnxruntime as ort
    so = ort.SessionOptions()
    if quiet:
        so.log_severity_level = 4  # the wrong-size check logs an expected error
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run(sess, b, h, w, tokens=1200):
    img = np.random.default_rng(0).random((b, 3, h, w), dtype=np.float32)
    return dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"image": img, "num_tokens": np.array(tokens, np.int64)})))


def check_plane_like(path: Path, outputs, sizes=((48, 64), (97, 131))):
    sess = session(path)
    assert [i.name for i in sess.get_inputs()] == ["image", "num_tokens"]
    assert [o.name for o in sess.get_outputs()] == list(outputs), [o.name for o in sess.get_outputs()]
    for h, w in sizes:
        o = run(sess, 2, h, w)
        r = plane_reference(h, w)
        if "points" in o:
            assert o["points"].shape == (2, h, w, 3) and o["points"].dtype == np.float32
            for b in range(2):
                np.testing.assert_allclose(o["points"][b], r["points"], rtol=2e-6, atol=1e-6)
        if "mask" in o:
            assert o["mask"].shape == (2, h, w)
            np.testing.assert_array_equal(o["mask"][1], r["mask"].astype(np.float32))
        if "normal" in o:
            assert o["normal"].shape == (2, h, w, 3)
            np.testing.assert_allclose(o["normal"][0, h // 2, w // 3], r["normal"], rtol=1e-6)
        if "metric_scale" in o:
            assert o["metric_scale"].shape == (2,)
            np.testing.assert_allclose(o["metric_scale"], SCALE0, rtol=0)
        if "points" in o:
            # MoGe post-processing with the known focal recovers the metric depth
            ms = float(o["metric_scale"][0]) if "metric_scale" in o else SCALE0
            mask = o["mask"][0] if "mask" in o else None
            post = ref.postprocess(o["points"][0], mask, ms, fx=r["fx"])
            assert abs(post["shift"] - SHIFT0 / SCALE0) < 1e-5, post["shift"]
            valid = post["mask"]
            np.testing.assert_allclose(post["depth"][valid], r["Z"][valid], rtol=1e-5)
            if mask is not None:
                assert valid.sum() == (h - 2) * (w - 2)
            # and the focal-free solve also finds it
            f_est, s_est = ref.recover_shift(o["points"][0], mask, None)
            assert abs(f_est - ref.focal_from_fx(r["fx"], w, h)) < 1e-4, f_est
            assert abs(s_est - SHIFT0 / SCALE0) < 1e-4, s_est
    print(f"ok  {path.name}: outputs {list(outputs)} at {sizes}, batch 2")


def time_model(path: Path, h=480, w=640, reps=3):
    sess = session(path, threads=1)
    feed = {"image": np.full((1, 3, h, w), 0.5, np.float32), "num_tokens": np.array(1200, np.int64)}
    sess.run(None, feed)
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        sess.run(None, feed)
        t.append(time.perf_counter() - t0)
    return min(t)


def check_baked(path: Path, depth=None, K=None, shift0=None, scale0=None):
    side = json.loads(path.with_suffix(".json").read_text())
    h, w = side["height"], side["width"]
    sess = session(path, quiet=True)
    o = run(sess, 2, h, w)
    assert o["points"].shape == (2, h, w, 3) and o["mask"].shape == (2, h, w) and o["metric_scale"].shape == (2,)
    if depth is not None:
        a = bake_arrays(depth, K, shift0, scale0)
        np.testing.assert_allclose(o["points"][1], a["points"], rtol=2e-6, atol=1e-6)
        np.testing.assert_array_equal(o["mask"][0], a["mask"])
        if side["centred"]:
            post = ref.postprocess(o["points"][0], o["mask"][0], float(o["metric_scale"][0]), fx=K[0])
            assert abs(post["shift"] - shift0 / scale0) < 1e-5, post["shift"]
            v = a["valid"]
            np.testing.assert_allclose(post["depth"][v], a["Z"][v], rtol=1e-5)
    try:
        run(sess, 1, h + 1, w)
        raise AssertionError("baked model accepted a wrong image size")
    except Exception as e:  # onnxruntime raises on the Expand
        if isinstance(e, AssertionError):
            raise
    print(f"ok  {path.name}: {w}x{h}, batch 2, wrong size rejected")


def check_fixed(path: Path, h=FIXED_H, w=FIXED_W):
    """Only image [1,3,h,w] (no num_tokens); plane values at h x w; other shapes refused."""
    sess = session(path, quiet=True)
    (inp,) = sess.get_inputs()
    assert inp.name == "image" and inp.shape == [1, 3, h, w] and inp.type == "tensor(float)", inp
    assert [o.shape for o in sess.get_outputs()] == [[1, h, w, 3], [1, h, w, 3], [1, h, w], [1]]
    img = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
    o = dict(zip([x.name for x in sess.get_outputs()], sess.run(None, {"image": img})))
    r = plane_reference(h, w)
    np.testing.assert_allclose(o["points"][0], r["points"], rtol=2e-6, atol=1e-6)
    np.testing.assert_array_equal(o["mask"][0], r["mask"].astype(np.float32))
    np.testing.assert_allclose(o["metric_scale"], SCALE0, rtol=0)
    for shape in ((1, 3, h + 1, w), (2, 3, h, w)):
        try:
            sess.run(None, {"image": np.zeros(shape, np.float32)})
            raise AssertionError(f"fixed export accepted {shape}")
        except Exception as e:  # onnxruntime's input shape check
            if isinstance(e, AssertionError):
                raise
    print(f"ok  {path.name}: image [1,3,{h},{w}] only, no num_tokens, plane values, other shapes rejected")


def check_fp16_plane(path: Path, sizes=((48, 64), (30, 40))):
    """float16 boundary; values = plane.onnx rounded to float16; the MoGe solve still recovers Z."""
    sess = session(path)
    assert [(i.name, i.type) for i in sess.get_inputs()] == [("image", "tensor(float16)"), ("num_tokens", "tensor(int64)")]
    assert all(o.type == "tensor(float16)" for o in sess.get_outputs())
    for h, w in sizes:
        img = np.random.default_rng(0).random((2, 3, h, w)).astype(np.float16)
        o = dict(zip([x.name for x in sess.get_outputs()],
                     sess.run(None, {"image": img, "num_tokens": np.array(1200, np.int64)})))
        r = plane_reference(h, w)
        assert o["points"].dtype == np.float16 and o["points"].shape == (2, h, w, 3)
        np.testing.assert_array_equal(o["points"][1], r["points"].astype(np.float32).astype(np.float16))
        np.testing.assert_array_equal(o["mask"][0], r["mask"].astype(np.float16))
        post = ref.postprocess(o["points"][0].astype(np.float32), o["mask"][0].astype(np.float32),
                               float(o["metric_scale"][0]), fx=r["fx"])
        v = post["mask"]
        np.testing.assert_allclose(post["depth"][v], r["Z"][v], rtol=2e-3)
    print(f"ok  {path.name}: float16 in/out at {sizes}, batch 2, depth within 2e-3")


def check_fp16_baked(path: Path, twin: Path):
    """Outputs = the float32 twin's rounded to float16; other sizes still fail."""
    side = json.loads(twin.with_suffix(".json").read_text())
    h, w = side["height"], side["width"]
    a, b = session(path, quiet=True), session(twin, quiet=True)
    tokens = np.array(1200, np.int64)
    o16 = a.run(None, {"image": np.zeros((1, 3, h, w), np.float16), "num_tokens": tokens})
    o32 = b.run(None, {"image": np.zeros((1, 3, h, w), np.float32), "num_tokens": tokens})
    for x, y in zip(o16, o32):
        assert x.dtype == np.float16
        np.testing.assert_array_equal(x, y.astype(np.float16))
    try:
        a.run(None, {"image": np.zeros((1, 3, h + 1, w), np.float16), "num_tokens": tokens})
        raise AssertionError("baked fp16 model accepted a wrong image size")
    except Exception as e:
        if isinstance(e, AssertionError):
            raise
    print(f"ok  {path.name}: = {twin.name} in float16, wrong size rejected")


def check_not_moge(path: Path):
    sess = session(path)
    img = np.ones((2, 3, 20, 30), np.float32)
    (logits,) = sess.run(None, {"input": img})
    assert logits.shape == (2, 10)
    print(f"ok  {path.name}: logits {logits.shape}")


# ------------------------------------------------------------------------ main

def build_all(outdir: Path, n: int, chain: int):
    outdir.mkdir(parents=True, exist_ok=True)
    models = {
        "plane.onnx": build_plane(),
        "no_metric_scale.onnx": build_plane("no_metric_scale", ("points", "mask")),
        "missing_mask.onnx": build_plane("missing_mask", ("points", "normal", "metric_scale")),
        "not_moge.onnx": build_not_moge(),
        "slow_plane.onnx": build_slow_plane(n, chain),
    }
    models["plane_fixed_48x36.onnx"] = fixed_shape_export(models["plane.onnx"], "plane_fixed_48x36", FIXED_H, FIXED_W)
    models["plane_fp16.onnx"] = fp16_boundary_export(models["plane.onnx"], "plane_fp16")
    for name, m in models.items():
        onnx.save(m, str(outdir / name))
        print(f"wrote {outdir / name} ({(outdir / name).stat().st_size} bytes)")
    # bakes of scripts/make_fixtures.py frames (96x72, K centred, fx == fy -> exactly consistent)
    tab = ROOT / "fixtures" / "tabletop"
    for name, rel, dscale, shift0, scale0 in TABLETOP_BAKES:
        src = tab / rel
        if not src.exists():
            print(f"skip {name}: {src} missing (run scripts/make_fixtures.py)")
            continue
        cams = json.loads((tab / "cameras.json").read_text())
        frame = next(json.loads(l) for l in (tab / "frames.jsonl").read_text().splitlines()
                     if l.strip() and json.loads(l)["depth"] == rel)
        Km = np.array(frame.get("K") or cams[frame["camera"]]["K"], np.float64)
        K = (Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2])
        m = write_baked(load_depth(src, dscale), K, shift0, scale0, outdir / name,
                        depth_src=os.path.relpath(src, outdir), depth_scale=dscale)
        if name == FP16_BAKE:
            out = outdir / FP16_BAKE.replace(".onnx", "_fp16.onnx")
            onnx.save(fp16_boundary_export(m, out.stem), str(out))
            print(f"wrote {out} ({out.stat().st_size} bytes)")
    depth, K = synthetic_tabletop()
    np.save(outdir / "baked_tabletop_synth_depth.npy", depth.astype(np.float32))
    write_baked(depth.astype(np.float32).astype(np.float64), K, 0.3, 0.9, outdir / "baked_tabletop_synth.onnx",
                depth_src="baked_tabletop_synth_depth.npy")


def check_all(outdir: Path, time_slow: bool):
    check_plane_like(outdir / "plane.onnx", ("points", "normal", "mask", "metric_scale"))
    check_plane_like(outdir / "no_metric_scale.onnx", ("points", "mask"))
    check_plane_like(outdir / "missing_mask.onnx", ("points", "normal", "metric_scale"))
    check_plane_like(outdir / "slow_plane.onnx", ("points", "normal", "mask", "metric_scale"), sizes=((48, 64), (72, 96)))
    check_not_moge(outdir / "not_moge.onnx")
    depth = np.load(outdir / "baked_tabletop_synth_depth.npy").astype(np.float64)
    side = json.loads((outdir / "baked_tabletop_synth.json").read_text())
    K = [side["K"][k] for k in ("fx", "fy", "cx", "cy")]
    check_baked(outdir / "baked_tabletop_synth.onnx", depth, K, side["shift0"], side["scale0"])
    check_fixed(outdir / "plane_fixed_48x36.onnx")
    check_fp16_plane(outdir / "plane_fp16.onnx")
    fp16_bake = outdir / FP16_BAKE.replace(".onnx", "_fp16.onnx")
    if fp16_bake.exists():
        check_fp16_baked(fp16_bake, outdir / FP16_BAKE)
    for p in sorted(outdir.glob("baked_*.onnx")):
        if p.name == "baked_tabletop_synth.onnx" or p.stem.endswith("_fp16"):
            continue
        side = json.loads(p.with_suffix(".json").read_text())
        src = (p.parent / side["depth"]) if side.get("depth") else None
        if src is not None and src.exists():
            K = [side["K"][k] for k in ("fx", "fy", "cx", "cy")]
            check_baked(p, load_depth(src, side.get("depth_scale")), K, side["shift0"], side["scale0"])
        else:
            check_baked(p)
    if time_slow:
        tp = time_model(outdir / "plane.onnx")
        ts = time_model(outdir / "slow_plane.onnx")
        print(f"1 thread, 1x3x480x640: plane.onnx {tp * 1e3:.1f} ms, slow_plane.onnx {ts * 1e3:.1f} ms per frame")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--outdir", type=Path, default=ROOT / "fixtures" / "models")
    ap.add_argument("--check-only", action="store_true", help="only validate the models in --outdir")
    ap.add_argument("--no-check", action="store_true")
    ap.add_argument("--no-time", action="store_true", help="skip timing slow_plane.onnx")
    ap.add_argument("--matmul-n", type=int, default=MATMUL_N, help="slow_plane: matrix size N")
    ap.add_argument("--matmul-chain", type=int, default=MATMUL_CHAIN, help="slow_plane: number of N x N MatMuls")
    ap.add_argument("--bake-depth", type=Path,
                    help="bake a model from this depth: (H,W) .npy in metres, or a 16-bit PNG with --depth-scale")
    ap.add_argument("--depth-scale", type=float, help="metres per unit of a 16-bit PNG depth (0 = invalid)")
    ap.add_argument("--K", help="fx,fy,cx,cy in pixels (with --bake-depth)")
    ap.add_argument("--shift0", type=float, default=0.5)
    ap.add_argument("--scale0", type=float, default=1.0)
    ap.add_argument("--out", type=Path, help="output .onnx (with --bake-depth)")
    a = ap.parse_args(argv)
    if a.bake_depth:
        if not (a.K and a.out):
            ap.error("--bake-depth needs --K and --out")
        depth = load_depth(a.bake_depth, a.depth_scale)
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2:
            ap.error(f"depth must be (H, W), got {depth.shape}")
        K = parse_K(a.K)
        try:
            src = os.path.relpath(a.bake_depth.resolve(), a.out.resolve().parent)
        except ValueError:
            src = str(a.bake_depth)
        write_baked(depth, K, a.shift0, a.scale0, a.out, depth_src=src, depth_scale=a.depth_scale)
        if not a.no_check:
            check_baked(a.out, depth, K, a.shift0, a.scale0)
        return
    if not a.check_only:
        build_all(a.outdir, a.matmul_n, a.matmul_chain)
    if not a.no_check:
        check_all(a.outdir, time_slow=not a.no_time)


if __name__ == "__main__":
    main()
