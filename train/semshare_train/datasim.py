"""The paper's synthetic flow set "Data_Sim": a CAM-120 image and a perturbed copy of it, with the
exact flow between them as ground truth.

The perturbation is a camera that differs from the original by its focal length (×[0.95, 1.05]),
its principal point (±10 px in x and y) and a rotation about its optical axis (±5°). For points
of the original image plane this is the homography (pixel-centre coordinates, `c` the principal
point)

    T(p) = s·R(θ)·(p − c) + c + t,

so image 2 is `I2(q) = I1(T⁻¹(q))` and the flow from image 1 to image 2 is `f(p) = T(p) − p`, in
the convention of `sharing.py`: `image1(p) ≈ image2(p + f(p))`. Where `T(p)` leaves image 2 the
flow is invalid; image 2 is zero where `T⁻¹(q)` leaves image 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from . import data

FOCAL_RANGE = (0.95, 1.05)
TRANSLATION_PX = 10.0
ROTATION_DEG = 5.0


@dataclass(frozen=True)
class Perturbation:
    scale: float
    rotation_rad: float
    tx: float
    ty: float

    @staticmethod
    def sample(rng: np.random.Generator, translation_px: float = TRANSLATION_PX) -> "Perturbation":
        return Perturbation(
            scale=float(rng.uniform(*FOCAL_RANGE)),
            rotation_rad=math.radians(float(rng.uniform(-ROTATION_DEG, ROTATION_DEG))),
            tx=float(rng.uniform(-translation_px, translation_px)),
            ty=float(rng.uniform(-translation_px, translation_px)),
        )

    def matrix(self, cx: float, cy: float) -> np.ndarray:
        """T as a 3×3 homography about the principal point (cx, cy)."""
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        to_c = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
        lin = np.array([[self.scale * c, -self.scale * s, 0.0], [self.scale * s, self.scale * c, 0.0], [0.0, 0.0, 1.0]])
        back = np.array([[1.0, 0.0, cx + self.tx], [0.0, 1.0, cy + self.ty], [0.0, 0.0, 1.0]])
        return back @ lin @ to_c


def pixel_grid(height: int, width: int) -> tuple[Tensor, Tensor]:
    y, x = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                          indexing="ij")
    return x, y


def apply(m: np.ndarray, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    mt = torch.from_numpy(m)
    z = mt[2, 0] * x + mt[2, 1] * y + mt[2, 2]
    return (mt[0, 0] * x + mt[0, 1] * y + mt[0, 2]) / z, (mt[1, 0] * x + mt[1, 1] * y + mt[1, 2]) / z


def sample_zeros(img: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Bilinear sample of (C, H, W) `img` at pixel coordinates (x, y), zeros outside."""
    _, h, w = img.shape
    grid = torch.stack([(x + 0.5) / w * 2 - 1, (y + 0.5) / h * 2 - 1], dim=-1)[None].to(img.dtype)
    return F.grid_sample(img[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]


def inside(x: Tensor, y: Tensor, width: int, height: int) -> Tensor:
    return (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)


def make_pair(img1: Tensor, t: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    """(image 2, flow (2, H, W) from image 1 to image 2, valid (H, W)) for (C, H, W) `img1` and T."""
    _, h, w = img1.shape
    x, y = pixel_grid(h, w)
    sx, sy = apply(np.linalg.inv(t), x, y)
    img2 = sample_zeros(img1, sx, sy)
    fx, fy = apply(t, x, y)
    flow = torch.stack([fx - x, fy - y]).float()
    valid = inside(fx, fy, w, h)
    return img2, flow, valid


def warp_back(img2: Tensor, flow: Tensor) -> Tensor:
    """image2(p + f(p)) for every pixel p of image 1 (bilinear, zeros outside)."""
    _, h, w = img2.shape
    x, y = pixel_grid(h, w)
    return sample_zeros(img2, x + flow[0].double(), y + flow[1].double())


class DataSimDataset(Dataset):
    """Data_Sim over the CAM-120 images of a split: item = dict(img1, img2 (normalised CHW),
    flow (2, H, W), flow_valid (H, W)). Each epoch draws fresh perturbations (seeded)."""

    def __init__(self, export: data.SimExport, part: str, val_fraction: float = 0.1,
                 size: tuple[int, int] | None = None, seed: int = 0, jitter: float = 0.2) -> None:
        self.export = export
        self.samples = export.split(part, val_fraction)
        self.size = size or export.size120
        self.seed = seed
        self.jitter = jitter
        self.epoch = 0
        intr = export.manifest["intrinsics"]["cam120"]
        sx, sy = self.size[0] / export.size120[0], self.size[1] / export.size120[1]
        self.cx = (intr["cx"] + 0.5) * sx - 0.5
        self.cy = (intr["cy"] + 0.5) * sy - 0.5

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        rng = np.random.default_rng((self.seed, self.epoch, index, 7))
        rgb = data.resize_rgb(data.read_png(self.export.path(self.samples[index].stem, "120.png"))[..., :3], self.size)
        rgb = data.colour_jitter([rgb], rng, self.jitter)[0]
        img1 = data.normalise(rgb)
        t = Perturbation.sample(rng).matrix(self.cx, self.cy)
        img2, flow, valid = make_pair(img1, t)
        return {"img1": img1, "img2": img2, "flow": flow, "flow_valid": valid}
