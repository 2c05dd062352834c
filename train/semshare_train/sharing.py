"""The semantics sharing module in PyTorch: stage I (homography), the maps between the views and
the feature warp — an independent implementation of what `service/src/model/sharing.rs` and
`service/src/model/rig.rs` document, built on `torch.nn.functional.grid_sample`.

Conventions (the same as the Rust module docs):
- pixel centres at integer coordinates; an image of width W spans [-0.5, W - 0.5];
- H = H(120→60) = K60 · R(120←60)ᵀ · K120⁻¹, R(120←60) = Rz·Ry·Rx of the rig's Euler angles;
- flow f from CAM-60 to the homography-warped CAM-120 image: a CAM-60 pixel p samples CAM-120
  at H⁻¹(p + f(p)); the reverse map solves p + f(p) = H q by p ← H q − f(p), 6 steps;
- a flow grid's values are in its own pixels; it is sampled with border padding;
- features are sampled bilinearly with border padding and zeroed where the map is invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

INVERSE_ITERATIONS = 6


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def rescaled(self, width: int, height: int) -> "Intrinsics":
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          width, height)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# shared/REFERENCE.md: the authors' calibration, measured at 1920×1208.
CAM120 = Intrinsics(967.1104, 964.5299, 967.1469, 629.2708, 1920, 1208)
CAM60 = Intrinsics(1796.6985, 1793.8564, 982.1333, 696.3526, 1920, 1208)
EULER_XYZ = (-0.01, 0.01, 0.005)


def rotation_60_in_120(euler_xyz: tuple[float, float, float]) -> np.ndarray:
    x, y, z = euler_xyz
    rx = np.array([[1, 0, 0], [0, np.cos(x), -np.sin(x)], [0, np.sin(x), np.cos(x)]])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rz = np.array([[np.cos(z), -np.sin(z), 0], [np.sin(z), np.cos(z), 0], [0, 0, 1]])
    return rz @ ry @ rx


def homography_120_to_60(size120: tuple[int, int], size60: tuple[int, int],
                         cam120: Intrinsics = CAM120, cam60: Intrinsics = CAM60,
                         euler_xyz: tuple[float, float, float] = EULER_XYZ) -> np.ndarray:
    """H(120→60) for images of size120 / size60, each (width, height)."""
    k120 = cam120.rescaled(*size120).matrix()
    k60 = cam60.rescaled(*size60).matrix()
    return k60 @ rotation_60_in_120(euler_xyz).T @ np.linalg.inv(k120)


def grid_centres(n: int, full: int) -> Tensor:
    """Full-resolution coordinates of the n pixel centres of a grid over an image of `full`."""
    return (torch.arange(n, dtype=torch.float64) + 0.5) * full / n - 0.5


def sample_border(src: Tensor, gx: Tensor, gy: Tensor) -> Tensor:
    """Bilinear sample of NCHW `src` at grid pixel coords (gx, gy) (each HxW), border padding."""
    _, _, h, w = src.shape
    nx = (gx + 0.5) / w * 2 - 1
    ny = (gy + 0.5) / h * 2 - 1
    grid = torch.stack([nx, ny], dim=-1)[None].to(src.dtype)
    return F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)


def flow_at(flow: Tensor, x: Tensor, y: Tensor, full: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Flow (1, 2, hf, wf; values in its own pixels) at CAM-60 full-res points, in full-res px."""
    _, _, hf, wf = flow.shape
    sx, sy = wf / full[0], hf / full[1]
    s = sample_border(flow.double(), (x + 0.5) * sx - 0.5, (y + 0.5) * sy - 0.5)[0]
    return s[0] / sx, s[1] / sy


def apply_h(h: np.ndarray, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    m = torch.from_numpy(h)
    px = m[0, 0] * x + m[0, 1] * y + m[0, 2]
    py = m[1, 0] * x + m[1, 1] * y + m[1, 2]
    pz = m[2, 0] * x + m[2, 1] * y + m[2, 2]
    return px / pz, py / pz, pz


def inside(x: Tensor, y: Tensor, size: tuple[int, int]) -> Tensor:
    return (x >= -0.5) & (x <= size[0] - 0.5) & (y >= -0.5) & (y <= size[1] - 0.5)


def map_60_to_120(h: np.ndarray, size120: tuple[int, int], size60: tuple[int, int], flow: Tensor | None,
                  grid60: tuple[int, int], grid120: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """For a grid60 = (h, w) grid over CAM-60: (coords (h, w, 2) in grid120 pixels, valid (h, w))."""
    y, x = torch.meshgrid(grid_centres(grid60[0], size60[1]), grid_centres(grid60[1], size60[0]), indexing="ij")
    u, v = flow_at(flow, x, y, size60) if flow is not None else (torch.zeros_like(x), torch.zeros_like(y))
    qx, qy, qz = apply_h(np.linalg.inv(h), x + u, y + v)
    valid = (qz > 0) & inside(qx, qy, size120)
    gx = (qx + 0.5) * grid120[1] / size120[0] - 0.5
    gy = (qy + 0.5) * grid120[0] / size120[1] - 0.5
    coords = torch.stack([gx, gy], dim=-1)
    return torch.where(valid[..., None], coords, torch.zeros_like(coords)), valid


def map_120_to_60(h: np.ndarray, size120: tuple[int, int], size60: tuple[int, int], flow: Tensor | None,
                  grid120: tuple[int, int], grid60: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """For a grid120 = (h, w) grid over CAM-120: (coords in grid60 pixels, valid)."""
    y, x = torch.meshgrid(grid_centres(grid120[0], size120[1]), grid_centres(grid120[1], size120[0]), indexing="ij")
    tx, ty, tz = apply_h(h, x, y)
    px, py = tx, ty
    if flow is not None:
        for _ in range(INVERSE_ITERATIONS):
            u, v = flow_at(flow, px, py, size60)
            px, py = tx - u, ty - v
    valid = (tz > 0) & inside(px, py, size60)
    gx = (px + 0.5) * grid60[1] / size60[0] - 0.5
    gy = (py + 0.5) * grid60[0] / size60[1] - 0.5
    coords = torch.stack([gx, gy], dim=-1)
    return torch.where(valid[..., None], coords, torch.zeros_like(coords)), valid


def warp_features(src: Tensor, coords: Tensor, valid: Tensor) -> Tensor:
    """Samples NCHW f32 `src` at coords (h, w, 2; src grid pixels), zero where invalid."""
    out = sample_border(src, coords[..., 0].float(), coords[..., 1].float())
    return out * valid[None, None].to(out.dtype)
