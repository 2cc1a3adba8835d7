"""Objects drawn as density fields: the segmentation camera's view of resting objects
(``render_objects``) and the soft OC's box-filtered footprints (``render_area``).

``render_objects``: the fraction of each pixel's ``supersample × supersample`` sample points
an object's top-down footprint covers — the segmentation camera of
``sim.camera.TopDownCamera`` (which ``PileEnv`` observes) reproduced in torch for resting
objects (cubes: the square of the cube's edge turned by its yaw; other kinds: the disc of
the footprint radius), at the camera's own sample points, so that flat cubes apart render
to the camera's field exactly. ``overlap="union"`` counts a sample covered by several
objects once, as the camera does. The planner's ``overlap="sum"`` adds every object's
coverage, scaled to its footprint's area, so the field's mass is the objects' wherever they
lie: the planner's cost charges mass a prediction loses (``Weights.conserve_mass``), and
the union of the objects OC stacks on one line at the blade's front would lose most of it,
as point sampling alone loses or gains up to 15 % of a cube as it moves across the samples.
Where objects lie apart the two differ by that scaling only.
"""

from __future__ import annotations

import math

import torch

from ..grid import Grid

SUPERSAMPLE = 4  # as sim.env.EnvConfig.supersample
# where the segmentation camera samples fine pixel (a, b) of a pixel, in fine pixels from the
# pixel's corner (x_min, y_min side): (a + 1, b), not the fine pixel's centre (a + ½, b + ½)
# — pybullet's TinyRenderer in this view, measured with single cubes (tests/test_oc.py)
CAMERA_SAMPLE = (1.0, 0.0)
OVERLAPS = ("sum", "union")
SHAPES = ("square", "disc")


def render_area(xy: torch.Tensor, grid: Grid, size: float) -> torch.Tensor:
    """Density field ``[..., H, W]`` of axis-aligned squares of side ``size`` at ``xy [...,
    K, 2]``: each pixel's covered area fraction, summed over the objects — the box-filtered
    footprint, continuous and piecewise linear in the centres (the soft OC's rendering; the
    yaw is dropped). Mass ``size² / resolution²`` an object inside the grid."""
    if xy.shape[-1] != 2:
        raise ValueError(f"xy must be [..., K, 2], got {tuple(xy.shape)}")
    batch, k = xy.shape[:-2], xy.shape[-2]
    flat = xy.reshape(-1, k, 2)
    b, (h, w) = flat.shape[0], grid.shape
    half = size / 2 / grid.resolution
    ij = grid.world_to_pixel(flat)
    lo, hi = ij - half, ij + half  # [B, K, 2] in pixels
    span = int(math.ceil(2 * half)) + 1
    cells = torch.floor(lo.detach()).long()[..., None] + torch.arange(span, device=flat.device)
    c = cells.to(flat.dtype)  # [B, K, 2, span]
    cover = (torch.minimum(hi[..., None], c + 1) - torch.maximum(lo[..., None], c)).clamp(min=0)
    frac = cover[:, :, 0, :, None] * cover[:, :, 1, None, :]  # [B, K, span, span]
    ci, cj = cells[:, :, 0], cells[:, :, 1]
    valid = ((ci >= 0) & (ci < h))[..., :, None] & ((cj >= 0) & (cj < w))[..., None, :]
    index = ci.clamp(0, h - 1)[..., :, None] * w + cj.clamp(0, w - 1)[..., None, :]
    frac = frac * valid.to(flat.dtype)
    out = flat.new_zeros(b, h * w).scatter_add(1, index.flatten(1), frac.flatten(1))
    return out.view(*batch, h, w)


def render_objects(
    xy: torch.Tensor,
    grid: Grid,
    yaw: torch.Tensor | None = None,
    size: float = 0.01,
    shape: str = "square",
    overlap: str = "sum",
    supersample: int = SUPERSAMPLE,
) -> torch.Tensor:
    """Density field ``[..., H, W]`` of objects at ``xy [..., K, 2]``: per pixel, the fraction
    of its ``supersample²`` sample points (where the camera samples its fine pixels,
    ``CAMERA_SAMPLE``) that an object's footprint covers. ``shape`` "square": a square of side ``size`` turned by
    ``yaw [..., K]`` (cubes resting flat; None: 0); "disc": a disc of diameter ``size``.
    ``overlap`` "union" counts a point under several objects once (the segmentation camera);
    "sum" adds every object's coverage, each scaled to the footprint's area (an object's
    mass is its area in pixels wherever it lies, the mean of the camera's over sub-pixel
    positions)."""
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    if overlap not in OVERLAPS:
        raise ValueError(f"overlap must be one of {OVERLAPS}, got {overlap!r}")
    if xy.shape[-1] != 2:
        raise ValueError(f"xy must be [..., K, 2], got {tuple(xy.shape)}")
    batch, k = xy.shape[:-2], xy.shape[-2]
    # float64 inside: a footprint side on a sample point (objects at whole millimetres) must
    # not fall either way with rounding
    flat = xy.reshape(-1, k, 2).double()
    b = flat.shape[0]
    if yaw is None:
        yaw = flat.new_zeros(b, k)
    yaw = yaw.to(flat.dtype).expand(*batch, k).reshape(b, k)
    h, w = grid.shape
    res, ss = grid.resolution, int(supersample)
    reach = size / math.sqrt(2) if shape == "square" else size / 2
    # the window: from the first pixel with a sample at or past the footprint's low side,
    # wide enough for every pixel with a sample at or before its high side
    span = int(math.floor(2 * reach / res + (ss - 1) / ss)) + 1
    offset = torch.tensor(CAMERA_SAMPLE, dtype=flat.dtype, device=flat.device)
    ij = grid.world_to_pixel(flat)
    origin = torch.ceil(ij - reach / res - (ss - 1 + offset) / ss).long()  # [B, K, 2]
    cells = torch.arange(span, device=flat.device)
    fine = torch.arange(ss, device=flat.device, dtype=flat.dtype)
    sub_i, sub_j = (fine + CAMERA_SAMPLE[0]) / ss, (fine + CAMERA_SAMPLE[1]) / ss
    # sample points of the window's pixels, relative to the object centre, in metres:
    # [B, K, span, ss] along each axis
    ci = origin[..., 0, None] + cells  # [B, K, span]
    cj = origin[..., 1, None] + cells
    px = ((ci[..., None].to(flat.dtype) + sub_i) * res + grid.x_min) - flat[..., 0, None, None]
    py = ((cj[..., None].to(flat.dtype) + sub_j) * res + grid.y_min) - flat[..., 1, None, None]
    dx = px[:, :, :, None, :, None]  # [B, K, span_i, 1, ss_a, 1]
    dy = py[:, :, None, :, None, :]  # [B, K, 1, span_j, 1, ss_b]
    if shape == "square":
        c = yaw.cos()[:, :, None, None, None, None]
        s = yaw.sin()[:, :, None, None, None, None]
        half = size / 2
        covered = ((c * dx + s * dy).abs() <= half) & ((c * dy - s * dx).abs() <= half)
    else:
        covered = dx * dx + dy * dy <= (size / 2) ** 2
    # [B, K, span, span, ss, ss] -> the pixel windows, fine samples kept apart for the union
    valid = (ci >= 0) & (ci < h)
    valid = valid[:, :, :, None] & ((cj >= 0) & (cj < w))[:, :, None, :]  # [B, K, span, span]
    index = (ci.clamp(0, h - 1)[:, :, :, None] * w + cj.clamp(0, w - 1)[:, :, None, :]).flatten(2)
    if overlap == "sum":
        frac = covered.to(flat.dtype).mean((-2, -1))  # [B, K, span, span]
        # each object's samples scaled to its footprint's area: point samples alone give a
        # 1 cm square 6 or 7 samples a side (±15 % of its mass) as it moves across them
        area = (size * size if shape == "square" else math.pi * size * size / 4) / res**2
        total = frac.sum((-2, -1), keepdim=True)
        frac = frac * (area / total.clamp(min=1e-12)) * valid.to(flat.dtype)
        out = flat.new_zeros(b, h * w).scatter_add_(1, index.flatten(1), frac.flatten(1))
    else:
        fine = covered.flatten(-2) & valid[..., None]  # [B, K, span, span, ss²]
        idx = (index[..., None] * ss * ss + torch.arange(ss * ss, device=flat.device)).flatten(1)
        n = h * w * ss * ss
        idx = idx + torch.arange(b, device=flat.device)[:, None] * n  # into the whole batch
        hit = torch.zeros(b * n, dtype=torch.bool, device=flat.device)
        hit[idx[fine.flatten(1)]] = True
        out = hit.view(b, h * w, ss * ss).to(flat.dtype).mean(-1)
    return out.view(*batch, h, w).to(xy.dtype)


__all__ = ["CAMERA_SAMPLE", "SUPERSAMPLE", "render_area", "render_objects"]
