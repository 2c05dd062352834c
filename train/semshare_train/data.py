"""Datasets over a `semshare sim export` folder (layout: `sim/README.md`).

- `SimExport`: the manifest, the split by scene, and readers for every file of a sample.
- `SegDataset`: single images of both cameras with their labels (stage `seg`).
- `PairDataset`: aligned CAM-120 / CAM-60 pairs with labels, the flow CAM-60 → warped CAM-120 and
  its validity, the reverse map, and the homography for the pair's (possibly resized) sizes
  (stages `flow`, `ffm`, `finetune`).

Resizing keeps the pixel-centre convention of `sharing.py`: an axis scaled by `s` maps `x` to
`(x + 0.5)·s − 0.5`, so `H' = S60 · H · S120⁻¹`, flow values scale by `s`, and flow / maps / labels
are resampled at the nearest source pixel centre (labels and the 1e10 marker stay exact).

Augmentation: colour jitter always (the two cameras get independent jitter in `SegDataset`, the
same jitter in `PairDataset` so the photometric flow loss still compares like with like);
horizontal flips only in `SegDataset`. `SegDataset` can also train on crops (`crop`): a window of
the full image at a random scale (`scales`: 1.0 = the export's pixels, 0.5 = the image halved),
centred with probability `rare_crop` on a random pixel of a rare class the image holds (person,
barrier, cycle; each present class equally likely), so that the network sees the daemon's object
sizes at a training cost of its crop size and sees the small classes far more often than their
share of the pixels. Flipping a pair would mirror the rig (CAM-60 would sit to
CAM-120's left, the Euler angles and principal points would mirror), so the pair no longer
matches the one rig `H` the daemon uses; pairs are never flipped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor
from torch.utils.data import Dataset

from .fixtures import IMAGENET_MEAN, IMAGENET_STD

CLASSES = ("background", "road", "person", "car", "barrier", "cycle")
RARE_CLASSES = (2, 4, 5)  # person, barrier, cycle: under 3 % of the pixels together
IGNORE_INDEX = 255
UNKNOWN_FLOW = 1e9  # Middlebury: a component above 1e9 is unknown (the export writes 1e10)
FLO_MAGIC = 202021.25


def read_flo(path: Path) -> np.ndarray:
    """Middlebury `.flo` → float32 (H, W, 2)."""
    with open(path, "rb") as f:
        magic = np.frombuffer(f.read(4), "<f4")[0]
        if magic != np.float32(FLO_MAGIC):
            raise ValueError(f"{path}: not a .flo file (magic {magic})")
        w, h = np.frombuffer(f.read(8), "<i4")
        data = np.frombuffer(f.read(), "<f4")
    if data.size != w * h * 2:
        raise ValueError(f"{path}: {data.size} values for {w}x{h}")
    return data.reshape(h, w, 2).copy()


def write_flo(path: Path, flow: np.ndarray) -> None:
    h, w, _ = flow.shape
    with open(path, "wb") as f:
        f.write(np.float32(FLO_MAGIC).tobytes())
        f.write(np.array([w, h], "<i4").tobytes())
        f.write(flow.astype("<f4").tobytes())


def read_png(path: Path) -> np.ndarray:
    return np.array(Image.open(path))


def normalise(rgb: np.ndarray) -> Tensor:
    """uint8 HxWx3 → the daemon's input: (u8 / 255 − mean) / std, CHW float32."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div(255)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (x - mean) / std


def denormalise(x: Tensor) -> Tensor:
    """The inverse of `normalise`, to 0..1 (any leading dimensions)."""
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(3, 1, 1)
    return x * std + mean


def scale_matrix(src: tuple[int, int], dst: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates of a (w, h) image → those of the same image resized to dst (w, h)."""
    sx, sy = dst[0] / src[0], dst[1] / src[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def nearest_index(n_dst: int, n_src: int) -> np.ndarray:
    """Index of the source pixel whose centre is nearest each destination pixel centre."""
    centres = (np.arange(n_dst) + 0.5) * n_src / n_dst - 0.5
    return np.clip(np.rint(centres), 0, n_src - 1).astype(np.int64)


def resize_nearest(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-centre resample of an (H, W, ...) array to size (w, h)."""
    if (a.shape[1], a.shape[0]) == size:
        return a
    return a[nearest_index(size[1], a.shape[0])][:, nearest_index(size[0], a.shape[1])]


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (rgb.shape[1], rgb.shape[0]) == size:
        return rgb
    return np.array(Image.fromarray(rgb).resize(size, Image.BILINEAR))


def crop_box(lab: np.ndarray, crop: tuple[int, int], scale: float, rng: np.random.Generator,
             rare_crop: float) -> tuple[float, float, float, float]:
    """The source window (x0, y0, x1, y1) in pixel-edge coordinates of `lab` (H, W) that becomes a
    `crop` (w, h) image at `scale` (crop pixels per source pixel). A scale too small for the image
    to fill the crop is raised until it does. With probability `rare_crop`, and if the image holds
    one, the window is centred (as far as the image allows) on a random pixel of a random rare
    class present; otherwise it is placed uniformly."""
    h, w = lab.shape[:2]
    scale = max(scale, crop[0] / w, crop[1] / h)
    rw, rh = crop[0] / scale, crop[1] / scale
    centre = None
    if rare_crop > 0 and rng.random() < rare_crop:
        present = [c for c in RARE_CLASSES if (lab == c).any()]
        if present:
            ys, xs = np.nonzero(lab == present[rng.integers(len(present))])
            k = rng.integers(len(ys))
            centre = (xs[k] + 0.5, ys[k] + 0.5)
    if centre is None:
        x0, y0 = rng.uniform(0, w - rw), rng.uniform(0, h - rh)
    else:
        x0 = min(max(centre[0] - rw / 2, 0.0), w - rw)
        y0 = min(max(centre[1] - rh / 2, 0.0), h - rh)
    return x0, y0, x0 + rw, y0 + rh


def crop_nearest(a: np.ndarray, box: tuple[float, float, float, float], size: tuple[int, int]) -> np.ndarray:
    """The window `box` (pixel edges) of an (H, W, ...) array resampled to size (w, h) at the
    nearest source pixel centre."""
    x0, y0, x1, y1 = box
    xs = np.clip(np.floor(x0 + (np.arange(size[0]) + 0.5) * (x1 - x0) / size[0]), 0, a.shape[1] - 1).astype(np.int64)
    ys = np.clip(np.floor(y0 + (np.arange(size[1]) + 0.5) * (y1 - y0) / size[1]), 0, a.shape[0] - 1).astype(np.int64)
    return a[ys][:, xs]


def crop_rgb(rgb: np.ndarray, box: tuple[float, float, float, float], size: tuple[int, int]) -> np.ndarray:
    """The window `box` of an RGB image, bilinear (antialiased when it shrinks), to size (w, h)."""
    return np.array(Image.fromarray(rgb).resize(size, Image.BILINEAR, box=box))


def colour_jitter(rgbs: list[np.ndarray], rng: np.random.Generator, strength: float) -> list[np.ndarray]:
    """The same brightness / contrast / saturation jitter (factors in 1 ± strength) on each image."""
    if strength <= 0:
        return rgbs
    b, c, s = rng.uniform(1 - strength, 1 + strength, size=3)
    out = []
    for rgb in rgbs:
        x = rgb.astype(np.float32) * b
        gray = x.mean(axis=2, keepdims=True)
        x = gray + (x - gray) * s
        x = x.mean() + (x - x.mean()) * c
        out.append(np.clip(np.rint(x), 0, 255).astype(np.uint8))
    return out


@dataclass(frozen=True)
class Sample:
    stem: str
    scene: int


class SimExport:
    """A `semshare sim export` folder: the manifest and the split by scene."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.manifest = json.loads((self.root / "manifest.json").read_text())
        if self.manifest.get("format") != "semshare-sim.v1":
            raise ValueError(f"{self.root}: manifest format {self.manifest.get('format')!r}")
        if tuple(self.manifest["classes"]) != CLASSES:
            raise ValueError(f"{self.root}: classes {self.manifest['classes']}, expected {CLASSES}")
        self.samples = [Sample(s["stem"], int(s["scene"])) for s in self.manifest["samples"]]
        intr = self.manifest["intrinsics"]
        self.size120 = (int(intr["cam120"]["width"]), int(intr["cam120"]["height"]))
        self.size60 = (int(intr["cam60"]["width"]), int(intr["cam60"]["height"]))
        self.h = np.array(self.manifest["homography_120_to_60"], dtype=np.float64)

    def split(self, part: str, val_fraction: float) -> list[Sample]:
        """`train` / `val` / `all`: the last `val_fraction` of the scenes (by index) are `val`,
        so consecutive frames of a sequence never straddle the split."""
        if part == "all":
            return list(self.samples)
        scenes = sorted({s.scene for s in self.samples})
        n_val = max(1, int(round(len(scenes) * val_fraction))) if len(scenes) > 1 else 0
        val_scenes = set(scenes[len(scenes) - n_val:])
        if part == "val":
            return [s for s in self.samples if s.scene in val_scenes]
        if part == "train":
            return [s for s in self.samples if s.scene not in val_scenes]
        raise ValueError(f"unknown split {part!r}")

    def path(self, stem: str, suffix: str) -> Path:
        return self.root / f"{stem}_{suffix}"

    def intrinsics(self, cam: str, size: tuple[int, int]) -> np.ndarray:
        """K of `cam` ("cam120" / "cam60") for its image resized to size (w, h)."""
        k = self.manifest["intrinsics"][cam]
        full = (int(k["width"]), int(k["height"]))
        m = np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])
        return scale_matrix(full, size) @ m

    def homography(self, size120: tuple[int, int], size60: tuple[int, int]) -> np.ndarray:
        """H(120→60) for images resized to size120 / size60 (each (w, h))."""
        return scale_matrix(self.size60, size60) @ self.h @ np.linalg.inv(scale_matrix(self.size120, size120))


def parse_size(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    w, h = text.lower().split("x")
    return int(w), int(h)


class SegDataset(Dataset):
    """Every image of both cameras in a split, each with its label map: item = (image, labels)."""

    def __init__(self, export: SimExport, part: str, val_fraction: float = 0.1,
                 size: tuple[int, int] | None = None, augment: bool = False, jitter: float = 0.2,
                 seed: int = 0, crop: tuple[int, int] | None = None,
                 scales: tuple[float, float] = (1.0, 1.0), rare_crop: float = 0.0) -> None:
        if crop is not None and size is not None:
            raise ValueError("SegDataset: a crop is cut from the export's full image; give crop or size, not both")
        if not 0 < scales[0] <= scales[1]:
            raise ValueError(f"SegDataset: scales {scales}: need 0 < min <= max")
        if not 0 <= rare_crop <= 1:
            raise ValueError(f"SegDataset: rare_crop {rare_crop}: a probability in [0, 1]")
        self.export = export
        self.items = [(s.stem, cam) for s in export.split(part, val_fraction) for cam in ("120", "60")]
        self.size = size
        self.augment = augment
        self.jitter = jitter
        self.seed = seed
        self.crop = crop
        self.scales = scales
        self.rare_crop = rare_crop
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor]:
        stem, cam = self.items[index]
        rgb = read_png(self.export.path(stem, f"{cam}.png"))[..., :3]
        lab = read_png(self.export.path(stem, f"{cam}_labels.png"))
        rng = np.random.default_rng((self.seed, self.epoch, index))
        if self.crop is not None:
            box = crop_box(lab, self.crop, rng.uniform(*self.scales), rng, self.rare_crop)
            rgb, lab = crop_rgb(rgb, box, self.crop), crop_nearest(lab, box, self.crop)
        else:
            size = self.size or (rgb.shape[1], rgb.shape[0])
            rgb, lab = resize_rgb(rgb, size), resize_nearest(lab, size)
        if self.augment:
            if rng.random() < 0.5:
                rgb, lab = rgb[:, ::-1], lab[:, ::-1]
            rgb = colour_jitter([rgb], rng, self.jitter)[0]
        return normalise(rgb), torch.from_numpy(np.ascontiguousarray(lab)).long()


class PairDataset(Dataset):
    """Aligned pairs. Item (a dict): `img120`, `img60` (normalised CHW), `lab120`, `lab60` (long),
    `flow` (2, h60, w60: CAM-60 → warped CAM-120, 0 where unknown), `flow_valid` (known and visible
    in CAM-120), `map120` (2, h120, w120: absolute CAM-60 coordinates, 0 where unknown),
    `map_valid`, `h` (3×3 float64 H(120→60) for these sizes), `k120`, `k60` (their intrinsics)."""

    def __init__(self, export: SimExport, part: str, val_fraction: float = 0.1,
                 size120: tuple[int, int] | None = None, size60: tuple[int, int] | None = None,
                 augment: bool = False, jitter: float = 0.2, seed: int = 0, with_flow: bool = True) -> None:
        self.export = export
        self.samples = export.split(part, val_fraction)
        self.size120 = size120 or export.size120
        self.size60 = size60 or export.size60
        self.augment = augment
        self.jitter = jitter
        self.seed = seed
        self.with_flow = with_flow
        self.epoch = 0
        self.h = export.homography(self.size120, self.size60)
        self.k120 = export.intrinsics("cam120", self.size120)
        self.k60 = export.intrinsics("cam60", self.size60)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        ex, stem = self.export, self.samples[index].stem
        rgb120 = resize_rgb(read_png(ex.path(stem, "120.png"))[..., :3], self.size120)
        rgb60 = resize_rgb(read_png(ex.path(stem, "60.png"))[..., :3], self.size60)
        if self.augment:
            rng = np.random.default_rng((self.seed, self.epoch, index))
            rgb120, rgb60 = colour_jitter([rgb120, rgb60], rng, self.jitter)
        item = {
            "img120": normalise(rgb120),
            "img60": normalise(rgb60),
            "lab120": torch.from_numpy(resize_nearest(read_png(ex.path(stem, "120_labels.png")), self.size120)).long(),
            "lab60": torch.from_numpy(resize_nearest(read_png(ex.path(stem, "60_labels.png")), self.size60)).long(),
            "h": torch.from_numpy(self.h),
            "k120": torch.from_numpy(self.k120),
            "k60": torch.from_numpy(self.k60),
        }
        if self.with_flow:
            item.update(self.flow_items(stem))
        return item

    def flow_items(self, stem: str) -> dict[str, Tensor]:
        ex = self.export
        flow = read_flo(ex.path(stem, "flow_60_to_120.flo"))
        occ60 = read_png(ex.path(stem, "60_occlusion.png"))
        known = (np.abs(flow) < UNKNOWN_FLOW).all(axis=2)
        valid = known & (occ60 == 0)
        rev = read_flo(ex.path(stem, "map_120_to_60.flo"))
        occ120 = read_png(ex.path(stem, "120_occlusion.png"))
        rev_valid = (np.abs(rev) < UNKNOWN_FLOW).all(axis=2) & (occ120 == 0)
        flow = np.where(known[..., None], flow, 0.0)
        rev = np.where(rev_valid[..., None], rev, 0.0)
        s60 = scale_matrix(ex.size60, self.size60)
        if self.size60 != ex.size60:
            flow = resize_nearest(flow, self.size60) * np.array([s60[0, 0], s60[1, 1]], np.float32)
            valid = resize_nearest(valid, self.size60)
        if self.size120 != ex.size120:
            rev = resize_nearest(rev, self.size120)
            rev_valid = resize_nearest(rev_valid, self.size120)
        if self.size60 != ex.size60:  # absolute CAM-60 coordinates follow CAM-60's resize
            rev = rev * np.array([s60[0, 0], s60[1, 1]], np.float32) + np.array([s60[0, 2], s60[1, 2]], np.float32)
            rev = np.where(rev_valid[..., None], rev, 0.0)
        return {
            "flow": torch.from_numpy(np.ascontiguousarray(flow, np.float32)).permute(2, 0, 1),
            "flow_valid": torch.from_numpy(np.ascontiguousarray(valid)),
            "map120": torch.from_numpy(np.ascontiguousarray(rev, np.float32)).permute(2, 0, 1),
            "map_valid": torch.from_numpy(np.ascontiguousarray(rev_valid)),
        }
