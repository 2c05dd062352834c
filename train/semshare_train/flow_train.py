"""Stage `flow` of `semshare_train.train`: PWC-Net (lite by default) for the sharing module, in the
convention of `sharing.py` (image 1 = CAM-60, image 2 = CAM-120 warped into CAM-60 by the stage-I
homography; `image1(p) ≈ image2(p + f(p))`).

The network runs in ptlflow's convention (`pwcnet.ptlflow_pipeline`: BGR in [0, 1], flow / 20 at
1/4), which is what `semshared infer --model pwcnet` runs; training crops are multiples of 64 so
no resize happens inside the pipeline.

Losses (`--flow-loss`, one run each, chained with `--init` as the paper does them in sequence):
- `sup`:      PWC-Net's multi-scale loss, `Σ_l α_l Σ_p ‖w_l(p) − ŵ_l(p)‖₂` per image over the
              valid pixels, α = 0.32, 0.08, 0.02, 0.01, 0.005 for levels 6..2, flows in the
              network's units (full-resolution pixels / 20), the ground truth downsampled by a
              valid-masked average; on the sim pairs' exact flow and on Data_Sim
              (`--flow-data sim,datasim`). Adam, the learning rate halved at 1/3, 2/3, 5/6 of the
              steps (the paper: 0.0005, halved at 100K, 200K, 250K of 300K).
- `unsup`:    `0.1·L1 + 1.0·SSIM + 1.0·smooth` (the paper's w1, w2, w3): L1 and SSIM (3×3,
              `(1 − SSIM) / 2`) between image 1 and image 2 warped back by the flow, where the
              warp lands inside image 2; first-order edge-aware smoothness of the flow / 20.
- `semantic`: cross-entropy between CAM-60's labels and CAM-120's labels (one-hot, homography-
              warped into CAM-60) warped by the flow: supervision at the class boundaries.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import ConcatDataset, Dataset

from . import data, datasim, sharing
from .pwcnet import DIV_FLOW, OUTPUT_STRIDE, PwcConfig, PwcNet, ptlflow_pipeline

LEVEL_WEIGHTS = {6: 0.32, 5: 0.08, 4: 0.02, 3: 0.01, 2: 0.005}
UNSUP_WEIGHTS = {"l1": 0.1, "ssim": 1.0, "smooth": 1.0}  # paper: w1, w2, w3


def build_pwc(name: str) -> PwcNet:
    return PwcNet(PwcConfig.lite() if name == "lite" else PwcConfig.nvlabs())


def pwc_config_of(sd: dict[str, Tensor]) -> str | None:
    """The PWC-Net configuration (`lite` or `nvlabs`) whose state dict `sd` is (its names and
    shapes); None for neither."""
    for name in ("lite", "nvlabs"):
        expected = build_pwc(name).state_dict()
        if expected.keys() == sd.keys() and all(expected[k].shape == sd[k].shape for k in sd):
            return name
    return None


def warp_120_into_60(img120: Tensor, h: np.ndarray, size60: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Stage I: CAM-120 (C, H, W) sampled at H⁻¹(p) for every CAM-60 pixel p; (image, inside)."""
    coords, valid = sharing.map_60_to_120(h, (img120.shape[2], img120.shape[1]), size60, None,
                                          (size60[1], size60[0]), tuple(img120.shape[1:]))
    out = sharing.sample_border(img120[None].double(), coords[..., 0], coords[..., 1])[0].float()
    return out * valid[None].float(), valid


def random_crop(item: dict[str, Tensor], crop: tuple[int, int] | None, rng: np.random.Generator) -> dict[str, Tensor]:
    if crop is None:
        return item
    h, w = item["img1"].shape[1:]
    cw, ch = crop
    if cw > w or ch > h:
        raise ValueError(f"crop {cw}x{ch} is larger than the {w}x{h} images")
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    return {k: v[..., y0:y0 + ch, x0:x0 + cw] for k, v in item.items()}


class SimFlowDataset(Dataset):
    """Pairs of an export: img1 = CAM-60, img2 = warped CAM-120 (RGB in [0, 1]), the exact flow,
    its validity (known, visible in CAM-120, inside the warped image), and with `labels` (for the
    semantic loss) `lab1` (CAM-60 labels) and `onehot2` (CAM-120's one-hot labels, warped like img2)."""

    def __init__(self, export: data.SimExport, part: str, val_fraction: float, crop: tuple[int, int] | None,
                 augment: bool, jitter: float, seed: int, labels: bool = False) -> None:
        self.labels = labels
        self.pairs = data.PairDataset(export, part, val_fraction, with_flow=True)
        self.crop = crop
        self.augment = augment
        self.jitter = jitter
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        ex, stem = self.pairs.export, self.pairs.samples[index].stem
        rng = np.random.default_rng((self.seed, self.epoch, index, 11))
        rgb60 = data.read_png(ex.path(stem, "60.png"))[..., :3]
        rgb120 = data.read_png(ex.path(stem, "120.png"))[..., :3]
        if self.augment:
            rgb60, rgb120 = data.colour_jitter([rgb60, rgb120], rng, self.jitter)
        img1 = torch.from_numpy(rgb60).permute(2, 0, 1).float() / 255
        img120 = torch.from_numpy(rgb120).permute(2, 0, 1).float() / 255
        if self.labels:
            lab120 = torch.from_numpy(data.read_png(ex.path(stem, "120_labels.png"))).long()
            img120 = torch.cat([img120, F.one_hot(lab120, len(data.CLASSES)).permute(2, 0, 1).float()])
        stacked, inside = warp_120_into_60(img120, ex.h, ex.size60)
        flow = self.pairs.flow_items(stem)
        item = {
            "img1": img1,
            "img2": stacked[:3],
            "flow": flow["flow"],
            "flow_valid": flow["flow_valid"] & inside,
        }
        if self.labels:
            item["lab1"] = torch.from_numpy(data.read_png(ex.path(stem, "60_labels.png"))).long()
            item["onehot2"] = stacked[3:]
        return random_crop(item, self.crop if self.augment else None, rng)


class DataSimFlowDataset(Dataset):
    """Data_Sim items in the flow stage's layout (RGB in [0, 1], no labels)."""

    def __init__(self, export: data.SimExport, part: str, val_fraction: float, crop: tuple[int, int] | None,
                 augment: bool, jitter: float, seed: int) -> None:
        self.inner = datasim.DataSimDataset(export, part, val_fraction, seed=seed, jitter=jitter if augment else 0.0)
        self.crop = crop
        self.augment = augment
        self.seed = seed

    @property
    def epoch(self) -> int:
        return self.inner.epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        self.inner.epoch = value

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        item = self.inner[index]
        rng = np.random.default_rng((self.seed, self.inner.epoch, index, 13))
        out = {
            "img1": data.denormalise(item["img1"]).clamp(0, 1),
            "img2": data.denormalise(item["img2"]).clamp(0, 1) * item["img2"].ne(0).any(0, keepdim=True),
            "flow": item["flow"],
            "flow_valid": item["flow_valid"],
        }
        return random_crop(out, self.crop if self.augment else None, rng)


class EpochConcat(ConcatDataset):
    """ConcatDataset that passes `epoch` on to its parts (they draw their augmentation from it)."""

    @property
    def epoch(self) -> int:
        return self.datasets[0].epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        for d in self.datasets:
            d.epoch = value


def build_datasets(args, export: data.SimExport) -> tuple[Dataset, dict[str, Dataset]]:
    crop = data.parse_size(args.crop)
    if crop and (crop[0] % OUTPUT_STRIDE or crop[1] % OUTPUT_STRIDE):
        raise SystemExit(f"--crop {args.crop}: both sides must be multiples of {OUTPUT_STRIDE}")
    kinds = args.flow_data.split(",")
    if args.flow_loss == "semantic" and kinds != ["sim"]:
        kinds = ["sim"]  # only the sim pairs have labels in both cameras
    makers = {"sim": SimFlowDataset, "datasim": DataSimFlowDataset}
    unknown = set(kinds) - set(makers)
    if unknown:
        raise SystemExit(f"--flow-data: unknown {sorted(unknown)}; expected sim and/or datasim")
    train_parts = [makers[k](export, "train", args.val_fraction, crop, True, args.jitter, args.seed) for k in kinds]
    for part in train_parts:
        if isinstance(part, SimFlowDataset):
            part.labels = args.flow_loss == "semantic"
    val = {k: makers[k](export, "val", args.val_fraction, None, False, 0.0, args.seed + 1) for k in kinds}
    return EpochConcat(train_parts), val


def network_input(img: Tensor) -> Tensor:
    return torch.flip(img, [-3])  # ptlflow's pwcnet takes BGR


def multiscale_gt(flow: Tensor, valid: Tensor, level: int, grid: tuple[int, int] | None = None) -> tuple[Tensor, Tensor]:
    """Ground truth / 20 at `level` (valid-masked average over 2^level blocks) and its validity;
    `grid` (h, w): the prediction's size where the image is not a multiple of 2^level (stride-2
    convolutions round up), the ground truth padded with invalid pixels to cover it."""
    k = 2**level
    if grid is not None:
        pad_h, pad_w = grid[0] * k - flow.shape[-2], grid[1] * k - flow.shape[-1]
        if pad_h < 0 or pad_w < 0:
            raise ValueError(f"a {grid} grid at level {level} does not cover {tuple(flow.shape[-2:])}")
        flow = F.pad(flow, (0, pad_w, 0, pad_h))
        valid = F.pad(valid.float(), (0, pad_w, 0, pad_h)) > 0.5
    v = valid[:, None].float()
    num = F.avg_pool2d(flow * v, k, k)
    den = F.avg_pool2d(v, k, k)
    return num / den.clamp(min=1e-6) / DIV_FLOW, (den[:, 0] > 0.5)


def supervised_loss(model: PwcNet, batch: dict[str, Tensor]) -> Tensor:
    taps: dict[str, Tensor] = {}
    final = model(network_input(batch["img1"]), network_input(batch["img2"]), taps)
    finest = model.cfg.finest_level
    loss = final.new_zeros(())
    for level in range(6, finest - 1, -1):
        pred = final if level == finest else taps[f"flow{level}"]
        gt, valid = multiscale_gt(batch["flow"], batch["flow_valid"], level)
        epe = torch.linalg.vector_norm(pred - gt, dim=1)
        loss = loss + LEVEL_WEIGHTS[level] * (epe * valid).sum()
    return loss / batch["img1"].shape[0]


def full_flow(model: PwcNet, img1: Tensor, img2: Tensor) -> Tensor:
    """The flow in input pixels (ptlflow's pipeline; differentiable)."""
    return ptlflow_pipeline(model, img1, img2)


def backward_warp(img2: Tensor, flow: Tensor) -> tuple[Tensor, Tensor]:
    """image2(p + f(p)) for a batch (bilinear, pixel centres at integers) and where it lands inside."""
    _, _, h, w = img2.shape
    ys, xs = torch.meshgrid(torch.arange(h, device=flow.device, dtype=flow.dtype),
                            torch.arange(w, device=flow.device, dtype=flow.dtype), indexing="ij")
    x, y = xs + flow[:, 0], ys + flow[:, 1]
    grid = torch.stack([(x + 0.5) / w * 2 - 1, (y + 0.5) / h * 2 - 1], -1)
    out = F.grid_sample(img2, grid, mode="bilinear", padding_mode="border", align_corners=False)
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    return out, inside


def ssim_map(a: Tensor, b: Tensor) -> Tensor:
    """(1 − SSIM) / 2 on 3×3 windows, per pixel and channel."""
    c1, c2 = 0.01**2, 0.03**2
    mu_a, mu_b = F.avg_pool2d(a, 3, 1, 1), F.avg_pool2d(b, 3, 1, 1)
    var_a = F.avg_pool2d(a * a, 3, 1, 1) - mu_a**2
    var_b = F.avg_pool2d(b * b, 3, 1, 1) - mu_b**2
    cov = F.avg_pool2d(a * b, 3, 1, 1) - mu_a * mu_b
    ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return ((1 - ssim) / 2).clamp(0, 1)


def smoothness(flow: Tensor, img: Tensor) -> Tensor:
    """First-order edge-aware smoothness of flow / 20 (weights exp(−10·|∇I|))."""
    f = flow / DIV_FLOW
    dfx, dfy = (f[..., :, 1:] - f[..., :, :-1]).abs(), (f[..., 1:, :] - f[..., :-1, :]).abs()
    wx = torch.exp(-10 * (img[..., :, 1:] - img[..., :, :-1]).abs().mean(1, keepdim=True))
    wy = torch.exp(-10 * (img[..., 1:, :] - img[..., :-1, :]).abs().mean(1, keepdim=True))
    return (dfx * wx).mean() + (dfy * wy).mean()


def unsupervised_loss(model: PwcNet, batch: dict[str, Tensor]) -> Tensor:
    img1, img2 = batch["img1"], batch["img2"]
    flow = full_flow(model, img1, img2)
    warped, inside = backward_warp(img2, flow)
    m = inside[:, None].float()
    n = (m.sum() * 3).clamp(min=1)
    l1 = ((warped - img1).abs() * m).sum() / n
    ssim = (ssim_map(warped, img1) * m).sum() / n
    return UNSUP_WEIGHTS["l1"] * l1 + UNSUP_WEIGHTS["ssim"] * ssim + UNSUP_WEIGHTS["smooth"] * smoothness(flow, img1)


def semantic_loss(model: PwcNet, batch: dict[str, Tensor]) -> Tensor:
    flow = full_flow(model, batch["img1"], batch["img2"])
    probs, inside = backward_warp(batch["onehot2"], flow)
    keep = inside & (batch["onehot2"].sum(1) > 0.5)  # the warped CAM-120 covers this CAM-60 pixel
    nll = -torch.log(probs.gather(1, batch["lab1"][:, None]).clamp(min=1e-4))[:, 0]
    return (nll * keep).sum() / keep.sum().clamp(min=1)


def loss(model: PwcNet, batch: dict[str, Tensor], kind: str) -> Tensor:
    if kind == "sup":
        return supervised_loss(model, batch)
    if kind == "unsup":
        return unsupervised_loss(model, batch)
    if kind == "semantic":
        return semantic_loss(model, batch)
    raise ValueError(kind)


@torch.no_grad()
def evaluate(model: PwcNet, val_sets: dict[str, Dataset], limit: int, device) -> dict[str, dict]:
    """AEPE over the valid pixels of each val set, at the full image size, next to zero flow's
    (for the sim pairs: the homography alone)."""
    model.eval()
    out = {}
    for name, ds in val_sets.items():
        sums = AepeSums()
        for i in range(len(ds) if not limit else min(limit, len(ds))):
            item = {k: v[None].to(device) for k, v in ds[i].items()}
            sums.add(full_flow(model, item["img1"], item["img2"])[0], item["flow"][0], item["flow_valid"][0])
        out[name] = sums.report()
    return out


class AepeSums:
    """The end-point error of a flow and of zero flow (for the sim pairs: the homography alone)
    over the valid pixels of several images, at full resolution."""

    def __init__(self) -> None:
        self.aepe = self.aepe_zero_flow = 0.0
        self.pixels = 0

    def add(self, flow: Tensor, truth: Tensor, valid: Tensor) -> None:
        """`flow`, `truth`: (2, H, W) in pixels; `valid`: (H, W) bool."""
        self.aepe += float(torch.linalg.vector_norm(flow - truth, dim=0)[valid].sum())
        self.aepe_zero_flow += float(torch.linalg.vector_norm(truth, dim=0)[valid].sum())
        self.pixels += int(valid.sum())

    def report(self) -> dict[str, float | int]:
        px = max(self.pixels, 1)
        return {"aepe": round(self.aepe / px, 4), "aepe_zero_flow": round(self.aepe_zero_flow / px, 4),
                "pixels": self.pixels}
