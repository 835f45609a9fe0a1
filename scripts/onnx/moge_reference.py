"""Independent numpy reference of MoGe-2's post-processing (``MoGeModel.infer``).

This module is the *reference* the Rust implementation is tested against. It
re-derives, from the behaviour of microsoft/MoGe (``moge/model/v2.py``,
``moge/utils/geometry_torch.py``, ``moge/utils/geometry_numpy.py``), the steps
that the exported ONNX graph does *not* contain. Only numpy is needed.

Conventions (all pixel indices are 0-based, ``col`` = x = width axis,
``row`` = y = height axis; ``D = sqrt(W**2 + H**2)`` is the image diagonal):

* Normalised view plane (MoGe ``normalized_view_plane_uv``)::

      u(col) = (2*col + 1 - W) / D        v(row) = (2*row + 1 - H) / D

  i.e. the image spans u in [-W/D, W/D], v in [-H/D, H/D] at pixel *edges*,
  pixel centres at the values above. The principal point is the image centre.

* MoGe "focal" is relative to the half diagonal::

      focal = 2 * fx / D            (fx in pixels, fx == fy assumed)
      fx    = focal * D / 2         (inverse)

  With cx = (W-1)/2, cy = (H-1)/2 one has (col-cx)/fx == u/focal and
  (row-cy)/fy == v/focal exactly.

* The ONNX ``points`` output (B,H,W,3) is affine-invariant: the true metric
  camera-space point of a pixel is::

      P_metric = (x, y, z + shift) * metric_scale

  where ``shift`` is not output by the network but solved from the point map
  (``recover_shift``). Only z is shifted; x, y, z are all scaled.  So a model
  that wants to encode metric points (X, Y, Z) with a chosen ``shift0`` (metres)
  and ``scale0`` outputs ``points = (X, Y, Z - shift0) / scale0`` and
  ``metric_scale = scale0``; the solver then finds ``shift = shift0 / scale0``
  and ``depth = (z + shift) * metric_scale = Z``.

* The shift solve (MoGe ``recover_focal_shift`` -> ``solve_optimal_shift``)::

      minimise_s  sum_{i valid}  || focal * (x_i, y_i) / (z_i + s) - (u_i, v_i) ||^2

  over the pixels of a 64x64 *nearest-neighbour* down-sampled copy of the map
  (points, uv and mask are all down-sampled with the same indices
  ``src = floor(dst * in / out)``, PyTorch ``F.interpolate(mode='nearest')``).
  ``valid`` = down-sampled ``mask > 0.5``. MoGe uses
  ``scipy.optimize.least_squares(method='lm', x0=0, ftol=1e-3)``; this module
  uses its own Levenberg-Marquardt iterated to full convergence, which agrees
  with MoGe to within MoGe's own (loose) tolerance and is exact on consistent
  synthetic data. If fewer than 2 valid pixels remain MoGe returns shift=0
  (focal=1).

* Depth and mask after the solve (``infer`` with ``force_projection=True``)::

      mask_binary = (mask > 0.5) & (z + shift > 0)
      depth       = (z + shift) * metric_scale        (inf where ~mask_binary)
      points      = unproject(depth, K)  with the centred normalised K

Functions here operate on a single image (no batch axis) unless noted.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

DOWNSAMPLE = (64, 64)  # (height, width) used by MoGe's recover_focal_shift
MASK_THRESHOLD = 0.5


def diagonal(width: int, height: int) -> float:
    return math.sqrt(width * width + height * height)


def normalized_view_plane_uv(width: int, height: int, dtype=np.float64) -> np.ndarray:
    """(H, W, 2) array of MoGe's (u, v) at pixel centres, formula above."""
    d = diagonal(width, height)
    u = (2.0 * np.arange(width, dtype=np.float64) + 1.0 - width) / d
    v = (2.0 * np.arange(height, dtype=np.float64) + 1.0 - height) / d
    uu, vv = np.meshgrid(u, v, indexing="xy")
    return np.stack([uu, vv], axis=-1).astype(dtype)


def focal_from_fx(fx: float, width: int, height: int) -> float:
    """MoGe focal (relative to half diagonal) from a pixel focal length."""
    return 2.0 * fx / diagonal(width, height)


def fx_from_focal(focal: float, width: int, height: int) -> float:
    return focal * diagonal(width, height) / 2.0


def focal_from_fov_x(fov_x_rad: float, width: int, height: int) -> float:
    """MoGe ``infer(fov_x=...)``: focal = (W/D) / tan(fov_x/2)."""
    return (width / diagonal(width, height)) / math.tan(fov_x_rad / 2.0)


def nearest_indices(in_size: int, out_size: int) -> np.ndarray:
    """PyTorch legacy 'nearest' source indices: floor(i * in / out), clamped.

    PyTorch computes ``floorf(i * (float)in/out)``; with out = 64 (a power of
    two) that float product is exact, so integer arithmetic reproduces it.
    """
    idx = (np.arange(out_size, dtype=np.int64) * in_size) // out_size
    return np.minimum(idx, in_size - 1)


def downsample_nearest(a: np.ndarray, size: Tuple[int, int] = DOWNSAMPLE) -> np.ndarray:
    """Nearest down/up-sample of the first two axes (H, W, ...) to ``size`` = (h, w)."""
    ri = nearest_indices(a.shape[0], size[0])
    ci = nearest_indices(a.shape[1], size[1])
    return a[ri][:, ci]


def _lm_scalar(residual, jacobian, x0: float = 0.0, max_iter: int = 200,
               xtol: float = 1e-13, lower: Optional[float] = None) -> float:
    """Minimise 0.5*||r(x)||^2 over a scalar x with Levenberg-Marquardt.

    ``lower``: x must stay > lower (z + s > 0 for every used point); a step
    that crosses it is rejected like a step that increases the cost.
    """
    x = float(x0)
    r = residual(x)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(max_iter):
        j = jacobian(x)
        g = float(j @ r)
        h = float(j @ j)
        if h == 0.0 or not math.isfinite(h):
            break
        improved = False
        converged = False
        for _ in range(60):
            step = -g / (h * (1.0 + lam))
            xn = x + step
            if lower is not None and not xn > lower:
                lam *= 10.0
                continue
            rn = residual(xn)
            cn = float(rn @ rn)
            if math.isfinite(cn) and cn <= cost:
                converged = abs(step) <= xtol * (1.0 + abs(x))
                x, r, cost = xn, rn, cn
                lam = max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        if not improved or converged:
            break
    return x


def solve_optimal_shift(uv: np.ndarray, xyz: np.ndarray, focal: float) -> float:
    """MoGe ``solve_optimal_shift``: argmin_s sum ||focal*xy/(z+s) - uv||^2.

    ``uv``: (N, 2), ``xyz``: (N, 3) of the valid down-sampled pixels. Starts at
    s = 0 like MoGe. Computation in float64.
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    xy, z = xyz[:, :2], xyz[:, 2]
    t = uv.ravel()

    def residual(s):
        return (focal * xy / (z + s)[:, None]).ravel() - t

    def jacobian(s):
        return (-focal * xy / ((z + s) ** 2)[:, None]).ravel()

    # MoGe starts from 0 without a bound; we keep z + s > 0 when 0 is feasible.
    lower = -float(z.min()) if z.min() > 0 else None
    return _lm_scalar(residual, jacobian, 0.0, lower=lower)


def solve_optimal_focal_shift(uv: np.ndarray, xyz: np.ndarray) -> Tuple[float, float]:
    """MoGe ``solve_optimal_focal_shift`` (focal unknown): returns (shift, focal).

    For a given s the optimal focal is closed-form
    f(s) = sum(p.uv) / sum(p.p), p = xy/(z+s); s minimises the residual of
    f(s)*p - uv (MoGe: LM with a 2-point numerical Jacobian; here likewise).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    xy, z = xyz[:, :2], xyz[:, 2]
    t = uv.ravel()

    def focal_of(s):
        p = xy / (z + s)[:, None]
        return float((p * uv).sum() / np.square(p).sum())

    def residual(s):
        p = xy / (z + s)[:, None]
        return (focal_of(s) * p).ravel() - t

    def jacobian(s):
        h = 1e-7 * (1.0 + abs(s))
        return (residual(s + h) - residual(s - h)) / (2.0 * h)

    lower = -float(z.min()) if z.min() > 0 else None
    s = _lm_scalar(residual, jacobian, 0.0, lower=lower)
    return s, focal_of(s)


def recover_shift(points: np.ndarray, mask: Optional[np.ndarray], focal: Optional[float] = None,
                  downsample_size: Tuple[int, int] = DOWNSAMPLE) -> Tuple[float, float]:
    """MoGe ``recover_focal_shift`` for one image.

    points: (H, W, 3) raw ``points`` output; mask: (H, W) raw float ``mask``
    output (thresholded here at > 0.5) or a bool array, or None (all valid).
    focal: known MoGe focal (``focal_from_fx``) or None to estimate it.
    Returns (focal, shift).
    """
    points = np.asarray(points)
    h, w = points.shape[:2]
    uv = normalized_view_plane_uv(w, h)
    pts_lr = downsample_nearest(points.astype(np.float64), downsample_size).reshape(-1, 3)
    uv_lr = downsample_nearest(uv, downsample_size).reshape(-1, 2)
    if mask is not None:
        m = np.asarray(mask)
        mb = m if m.dtype == bool else (m > MASK_THRESHOLD)
        m_lr = downsample_nearest(mb, downsample_size).reshape(-1)
        pts_lr, uv_lr = pts_lr[m_lr], uv_lr[m_lr]
    if uv_lr.shape[0] < 2:
        return (1.0 if focal is None else float(focal)), 0.0
    if focal is None:
        s, f = solve_optimal_focal_shift(uv_lr, pts_lr)
        return f, s
    return float(focal), solve_optimal_shift(uv_lr, pts_lr, focal)


def intrinsics_from_focal(focal: float, width: int, height: int) -> np.ndarray:
    """MoGe's normalised intrinsics (image spans [0,1]x[0,1], centre 0.5,0.5)."""
    d = diagonal(width, height)
    fx_n = focal / 2.0 * d / width   # == focal/2 * sqrt(1+a^2)/a, a = W/H
    fy_n = focal / 2.0 * d / height  # == focal/2 * sqrt(1+a^2)
    return np.array([[fx_n, 0.0, 0.5], [0.0, fy_n, 0.5], [0.0, 0.0, 1.0]])


def postprocess(points: np.ndarray, mask: Optional[np.ndarray], metric_scale: Optional[float],
                fx: Optional[float] = None) -> dict:
    """numpy version of ``MoGeModel.infer`` (force_projection=True, apply_mask=True)
    for one image. ``fx`` in pixels (None -> estimate focal).

    Returns dict(depth (H,W), mask (H,W) bool, points (H,W,3) metric, focal, shift,
    fx (pixels), intrinsics (normalised 3x3)). Depth/points are +inf outside the mask.
    """
    points = np.asarray(points, np.float64)
    h, w = points.shape[:2]
    focal = None if fx is None else focal_from_fx(fx, w, h)
    focal, shift = recover_shift(points, mask, focal)
    z = points[..., 2] + shift
    mb = np.ones((h, w), bool) if mask is None else (np.asarray(mask) > MASK_THRESHOLD)
    mb &= z > 0
    depth = z * (1.0 if metric_scale is None else float(metric_scale))
    fx_pix = fx_from_focal(focal, w, h)
    # force_projection: re-unproject depth with the centred intrinsics
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    cols = np.arange(w, dtype=np.float64)
    rows = np.arange(h, dtype=np.float64)
    xs = ((cols - cx) / fx_pix)[None, :] * depth
    ys = ((rows - cy) / fx_pix)[:, None] * depth
    pts = np.stack([xs, ys, depth], -1)
    depth = np.where(mb, depth, np.inf)
    pts = np.where(mb[..., None], pts, np.inf)
    return dict(depth=depth, mask=mb, points=pts, focal=focal, shift=shift, fx=fx_pix,
                intrinsics=intrinsics_from_focal(focal, w, h))


if __name__ == "__main__":  # tiny self-test on a synthetic consistent map
    W, H, fx = 64, 48, 0.9 * 64
    uv = normalized_view_plane_uv(W, H)
    f = focal_from_fx(fx, W, H)
    Z = 2.0 + 0.5 * uv[..., 1]
    X, Y = uv[..., 0] / f * Z, uv[..., 1] / f * Z
    shift0, scale0 = 0.7, 1.9
    pts = np.stack([X, Y, Z - shift0], -1) / scale0
    out = postprocess(pts, None, scale0, fx=fx)
    assert abs(out["shift"] - shift0 / scale0) < 1e-9, out["shift"]
    assert np.allclose(out["depth"], Z, rtol=1e-9)
    f_est, s_est = recover_shift(pts, None, None)
    assert abs(f_est - f) < 1e-6 and abs(s_est - shift0 / scale0) < 1e-6, (f_est, s_est)
    print("moge_reference self-test ok: shift", out["shift"], "focal", f_est)
