"""The dual-camera scene parser in PyTorch: the reference the Rust `model::dual` is checked against.

One file holds a whole model under prefixes: `seg.` (torchvision `lraspp_mobilenet_v3_large`),
`ffm60.` / `ffm120.` (`semshare_train.ffm`), `flow.` (a PWC-Net, loosely coupled, or the tightly
coupled flow decoders) and `light.` (the tightly coupled CAM-60 pyramid). Its safetensors metadata
names the architecture:

- `semshare.mode`: `baseline`, `loosely` or `tightly`;
- `semshare.ffm60`, `semshare.ffm120`: `basic`, `residual` or `bottleneck`;
- `semshare.flow`: `none` (stage I only: the homography-only ablation) or `pwc` (a PWC-Net under
  `flow.`, its configuration read from the tensor shapes; loosely) or `tight` (tightly);
- `semshare.flow_scale`: for `pwc`, the flow network's working scale of the CAM-60 image
  (default 0.4);
- `semshare.classes`: the number of classes.

Images enter as RGB in [0, 1], NCHW (`img120`, `img60`); the segmentation network and the light
pyramid see them ImageNet-normalised, the PWC-Net as they are.

Loosely coupled forward pass (sizes are each camera's own):
1. CAM-120: `logits120 = seg(cam120)` at 1/8.
2. CAM-60: the light CNN is the same backbone's `features[0..=6]` (1/8, 40 channels), same weights.
   With `flow = pwc`, stage I samples both images onto the flow network's grid over CAM-60
   (`flow_net_size`: 0.4 × the CAM-60 size, each side rounded up to a multiple of 64; grid pixel
   centres placed like every grid here, `(i + 0.5)·W/w − 0.5`): CAM-60 bilinearly, CAM-120 at
   `H⁻¹` of each point (border padding), and `flow = pwc(net60, warped120) · 20 / 2^L` is the flow
   on the network's 1/2^L grid, in that grid's pixels.
3. Sharing: `shared60 = warp(logits120, m60→120)`, `logits60 = ffm60(light60, shared60)`;
   `shared120 = warp(logits60, m120→60)`, `fused = ffm120(logits120, shared120)`, and CAM-120
   keeps `logits120` outside the overlap (where m120→60 is invalid).
4. Labels: bilinear upsample (align_corners=False) of each camera's logits to its image, argmax.

Tightly coupled (`DualTightly`): the CAM-60 light CNN is `light.`, a 4-level pyramid of PWC-style
convs (3×3 + LeakyReLU(0.1); `conv{l}a` stride 2, `conv{l}b`) with the segmentation backbone's
channel counts at 1/4, 1/8 and 1/16 (24, 40, 112; level 1 has 16). The flow decoders `flow.`
(levels 4 → 2, i.e. 1/16 → 1/4, NVlabs names `conv{l}_{i}`, `predict_flow{l}`, `deconv{l}`,
`upfeat{l}`, chain decoders) correlate CAM-60's pyramid with the segmentation backbone's own
CAM-120 features (`features[3]`, `[6]`, `[12]`) homography-warped into CAM-60's grid of each
level: no second feature extractor. An upsampled flow or feature map is cropped to the finer
level's size (odd sizes). The 1/8 level (40 channels) is the light CNN output the fusion uses,
and the finest flow · 20 / 4 is the flow on CAM-60's 1/4 grid.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn, Tensor
from torchvision.models.segmentation.lraspp import LRASPP

from . import sharing
from .fixtures import IMAGENET_MEAN, IMAGENET_STD
from .pwcnet import DIV_FLOW, OUTPUT_STRIDE, LEAKY_SLOPE, PwcNet, conv, cost_volume, deconv, predict_flow, warp

LIGHT_LAST_FEATURE = 6  # backbone.features index ending the 1/8 stage (40 channels)
FLOW_SCALE = 0.4
# Tightly coupled: the segmentation backbone's features reused per pyramid level (stride 2^l).
TIGHT_SEG_FEATURES = {2: 3, 3: 6, 4: 12}
SEG_LOW_FEATURE = 4  # LR-ASPP's "low" input (torchvision: the backbone's features[4])
TIGHT_CHANNELS = (16, 24, 40, 112)  # light pyramid levels 1..4
TIGHT_DECODER = (32, 32, 24, 16, 8)
TIGHT_FINEST, TIGHT_COARSEST = 2, 4


def normalize(img: Tensor) -> Tensor:
    mean = torch.tensor(IMAGENET_MEAN, dtype=img.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=img.dtype).view(1, 3, 1, 1)
    return (img - mean) / std


def flow_net_size(size60: tuple[int, int], scale: float = FLOW_SCALE) -> tuple[int, int]:
    """(height, width) of the flow network's input for CAM-60 images of size60 = (w, h)."""
    def side(v: int) -> int:
        working = max(1, math.floor(v * scale + 0.5))
        return -(-working // OUTPUT_STRIDE) * OUTPUT_STRIDE
    return side(size60[1]), side(size60[0])


def stage_one_images(img120: Tensor, img60: Tensor, h: np.ndarray, net_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Stage I: CAM-60 and the homography-warped CAM-120 on the flow network's grid (f64 sampling)."""
    hn, wn = net_size
    _, _, h60, w60 = img60.shape
    y, x = torch.meshgrid(sharing.grid_centres(hn, h60), sharing.grid_centres(wn, w60), indexing="ij")
    net60 = sharing.sample_border(img60.double(), x, y).float()
    qx, qy, _ = sharing.apply_h(np.linalg.inv(h), x, y)
    warped120 = sharing.sample_border(img120.double(), qx, qy).float()
    return net60, warped120


def light_loosely(seg: LRASPP, x60: Tensor) -> Tensor:
    for name, module in seg.backbone.items():
        x60 = module(x60)
        if int(name) == LIGHT_LAST_FEATURE:
            return x60
    raise AssertionError("the backbone ended before the 1/8 stage")


def share(h: np.ndarray, size120, size60, flow, logits120, light60, ffm60, ffm120) -> dict[str, Tensor]:
    grid120 = tuple(logits120.shape[2:])
    grid60 = tuple(light60.shape[2:])
    coords, valid = sharing.map_60_to_120(h, size120, size60, flow, grid60, grid120)
    shared60 = sharing.warp_features(logits120, coords, valid)
    logits60 = ffm60(light60, shared60)
    coords, valid = sharing.map_120_to_60(h, size120, size60, flow, grid120, grid60)
    shared120 = sharing.warp_features(logits60, coords, valid)
    fused = ffm120(logits120, shared120)
    out120 = torch.where(valid[None, None], fused, logits120)
    return {
        "logits120": out120,
        "logits60": logits60,
        "seg_logits120": logits120,
        "shared60": shared60,
        "shared120": shared120,
        "overlap120": valid.to(torch.uint8),
    }


class DualLoosely(nn.Module):
    def __init__(self, seg: LRASPP, ffm60: nn.Module, ffm120: nn.Module, flow: PwcNet | None = None,
                 flow_scale: float = FLOW_SCALE) -> None:
        super().__init__()
        self.seg = seg
        self.ffm60 = ffm60
        self.ffm120 = ffm120
        self.flow = flow
        self.flow_scale = flow_scale

    def light(self, x60: Tensor) -> Tensor:
        """The light CNN on an ImageNet-normalised CAM-60 image (what training batches hold)."""
        return light_loosely(self.seg, x60)

    def estimate_flow(self, img120: Tensor, img60: Tensor, h: np.ndarray) -> Tensor:
        size60 = (img60.shape[3], img60.shape[2])
        net60, warped120 = stage_one_images(img120, img60, h, flow_net_size(size60, self.flow_scale))
        raw = self.flow(net60, warped120)
        return raw * (DIV_FLOW / 2 ** self.flow.cfg.finest_level)

    def forward(self, img120: Tensor, img60: Tensor, h: np.ndarray, flow: Tensor | None = None) -> dict[str, Tensor]:
        """`flow`: an external flow (1, 2, hf, wf) in its grid's pixels; else the model's own, if any."""
        size120 = (img120.shape[3], img120.shape[2])
        size60 = (img60.shape[3], img60.shape[2])
        if flow is None and self.flow is not None:
            flow = self.estimate_flow(img120, img60, h)
        logits120 = self.seg.classifier(self.seg.backbone(normalize(img120)))
        light60 = light_loosely(self.seg, normalize(img60))
        out = share(h, size120, size60, flow, logits120, light60, self.ffm60, self.ffm120)
        if flow is not None:
            out["flow"] = flow
        return out


class LightPyramid(nn.Module):
    """The tightly coupled CAM-60 light CNN (`light.`): levels 1..4, strides 2..16."""

    def __init__(self, channels: tuple[int, ...] = TIGHT_CHANNELS) -> None:
        super().__init__()
        cin = 3
        for level, cout in enumerate(channels, start=1):
            setattr(self, f"conv{level}a", conv(cin, cout, stride=2))
            setattr(self, f"conv{level}b", conv(cout, cout))
            cin = cout
        self.levels = len(channels)

    def forward(self, x: Tensor) -> list[Tensor]:
        out = []
        for level in range(1, self.levels + 1):
            x = getattr(self, f"conv{level}b")(getattr(self, f"conv{level}a")(x))
            out.append(x)
        return out


class TightFlow(nn.Module):
    """The tightly coupled flow decoders (`flow.`), levels 4 → 2, chain (no dense connections)."""

    def __init__(self, channels: tuple[int, ...] = TIGHT_CHANNELS, decoder: tuple[int, ...] = TIGHT_DECODER) -> None:
        super().__init__()
        nd = 81
        for level in range(TIGHT_COARSEST, TIGHT_FINEST - 1, -1):
            cin = nd if level == TIGHT_COARSEST else nd + channels[level - 1] + 4
            for i, cout in enumerate(decoder):
                setattr(self, f"conv{level}_{i}", conv(cin, cout))
                cin = cout
            setattr(self, f"predict_flow{level}", predict_flow(cin))
            if level > TIGHT_FINEST:
                setattr(self, f"deconv{level}", deconv(2, 2))
                setattr(self, f"upfeat{level}", deconv(cin, 2))

    def forward(self, p60: list[Tensor], w120: dict[int, Tensor], taps: dict[int, Tensor] | None = None) -> Tensor:
        """`p60[l-1]`: CAM-60 level l; `w120[l]`: CAM-120 features warped onto the same grid.
        Returns the finest flow divided by 20 (in CAM-60 full-resolution pixels / 20); `taps`, if
        given, receives every level's flow in the same units (for the multi-scale loss)."""
        up_flow = up_feat = None
        flow = None
        for level in range(TIGHT_COARSEST, TIGHT_FINEST - 1, -1):
            c1, c2 = p60[level - 1], w120[level]
            if level == TIGHT_COARSEST:
                x = cost_volume(c1, c2)
            else:
                hh, ww = c1.shape[2:]
                up_flow, up_feat = up_flow[..., :hh, :ww], up_feat[..., :hh, :ww]
                corr = cost_volume(c1, warp(c2, up_flow * (DIV_FLOW / 2**level)))
                x = torch.cat((corr, c1, up_flow, up_feat), 1)
            for i in range(5):
                x = getattr(self, f"conv{level}_{i}")(x)
            flow = getattr(self, f"predict_flow{level}")(x)
            if taps is not None:
                taps[level] = flow
            if level > TIGHT_FINEST:
                up_flow = getattr(self, f"deconv{level}")(flow)
                up_feat = getattr(self, f"upfeat{level}")(x)
        return flow


def seg_features(seg: LRASPP, x120: Tensor) -> tuple[dict[int, Tensor], Tensor]:
    """The segmentation network on an ImageNet-normalised CAM-120 image: (its backbone features
    the tightly coupled flow decoders reuse, by pyramid level; the logits at 1/8)."""
    feats120, low, x = {}, None, x120
    for name, module in seg.backbone.items():
        x = module(x)
        if int(name) == SEG_LOW_FEATURE:
            low = x
        for level, index in TIGHT_SEG_FEATURES.items():
            if int(name) == index:
                feats120[level] = x
    return feats120, seg.classifier({"low": low, "high": x})


class DualTightly(nn.Module):
    def __init__(self, seg: LRASPP, light: LightPyramid, flow: TightFlow, ffm60: nn.Module, ffm120: nn.Module) -> None:
        super().__init__()
        self.seg = seg
        self.light = light
        self.flow = flow
        self.ffm60 = ffm60
        self.ffm120 = ffm120

    def forward(self, img120: Tensor, img60: Tensor, h: np.ndarray) -> dict[str, Tensor]:
        size120 = (img120.shape[3], img120.shape[2])
        size60 = (img60.shape[3], img60.shape[2])
        feats120, logits120 = seg_features(self.seg, normalize(img120))
        p60 = self.light(normalize(img60))
        w120 = {}
        for level, f in feats120.items():
            grid60 = tuple(p60[level - 1].shape[2:])
            coords, valid = sharing.map_60_to_120(h, size120, size60, None, grid60, tuple(f.shape[2:]))
            w120[level] = sharing.warp_features(f, coords, valid)
        flow = self.flow(p60, w120) * (DIV_FLOW / 2**TIGHT_FINEST)
        out = share(h, size120, size60, flow, logits120, p60[2], self.ffm60, self.ffm120)
        out["flow"] = flow
        for level in (2, 3, 4):
            out[f"warped120_{level}"] = w120[level]
        return out


#: The optional per-class offsets of a calibrated dual file (`calibrate.py`), by output.
LOGIT_BIAS = {"logit_bias60": "logits60", "logit_bias120": "logits120"}


class WithLogitBias(nn.Module):
    """A dual model whose cameras' final logits get per-class offsets (a calibrated file's
    `logit_bias60` / `logit_bias120`), added after everything else as `DualModel::join` does."""

    def __init__(self, model: nn.Module, bias: dict[str, Tensor]) -> None:
        super().__init__()
        unknown = set(bias) - set(LOGIT_BIAS)
        if unknown:
            raise ValueError(f"unknown logit offsets {sorted(unknown)}")
        self.model = model
        self.bias = bias

    def forward(self, *args, **kwargs) -> dict[str, Tensor]:
        out = self.model(*args, **kwargs)
        for name, b in self.bias.items():
            key = LOGIT_BIAS[name]
            out[key] = out[key] + b.view(1, -1, 1, 1)
        return out


def labels(logits: Tensor, height: int, width: int) -> Tensor:
    return labels_and_margin(logits, height, width)[0]


def labels_and_margin(logits: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Argmax of the upsampled logits (uint8 [H, W]) and its top-1 − top-2 margin (f32 [H, W])."""
    up = F.interpolate(logits, size=(height, width), mode="bilinear", align_corners=False)
    top = up[0].topk(2, dim=0).values
    return up[0].argmax(dim=0).to(torch.uint8), (top[0] - top[1]).contiguous()
