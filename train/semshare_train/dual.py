"""The dual-camera scene parser in PyTorch: the reference the Rust `model::dual` is checked against.

One file holds a whole model under prefixes: `seg.` (torchvision `lraspp_mobilenet_v3_large`),
`ffm60.` / `ffm120.` (`semshare_train.ffm`), and later `flow.` (PWC-Net) and `light.` (tightly
coupled). Its safetensors metadata names the architecture:

- `semshare.mode`: `baseline`, `loosely` or `tightly`;
- `semshare.ffm60`, `semshare.ffm120`: `basic`, `residual` or `bottleneck`;
- `semshare.flow`: `none` (stage I only: the homography-only ablation) or a PWC-Net configuration;
- `semshare.classes`: the number of classes.

Loosely coupled forward pass (sizes are each camera's own):
1. CAM-120: `logits120 = seg(cam120)` at 1/8.
2. CAM-60: the light CNN is the same backbone's `features[0..=6]` (1/8, 40 channels), same weights.
3. Sharing: `shared60 = warp(logits120, m60→120)`, `logits60 = ffm60(light60, shared60)`;
   `shared120 = warp(logits60, m120→60)`, `fused = ffm120(logits120, shared120)`, and CAM-120
   keeps `logits120` outside the overlap (where m120→60 is invalid).
4. Labels: bilinear upsample (align_corners=False) of each camera's logits to its image, argmax.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn, Tensor
from torchvision.models.segmentation.lraspp import LRASPP

from . import sharing

LIGHT_LAST_FEATURE = 6  # backbone.features index ending the 1/8 stage (40 channels)


class DualLoosely(nn.Module):
    def __init__(self, seg: LRASPP, ffm60: nn.Module, ffm120: nn.Module) -> None:
        super().__init__()
        self.seg = seg
        self.ffm60 = ffm60
        self.ffm120 = ffm120

    def light(self, x60: Tensor) -> Tensor:
        for name, module in self.seg.backbone.items():
            x60 = module(x60)
            if int(name) == LIGHT_LAST_FEATURE:
                return x60
        raise AssertionError("the backbone ended before the 1/8 stage")

    def forward(self, x120: Tensor, x60: Tensor, h: np.ndarray, flow: Tensor | None) -> dict[str, Tensor]:
        size120 = (x120.shape[3], x120.shape[2])
        size60 = (x60.shape[3], x60.shape[2])
        logits120 = self.seg.classifier(self.seg.backbone(x120))
        light60 = self.light(x60)
        grid120 = tuple(logits120.shape[2:])
        grid60 = tuple(light60.shape[2:])
        coords, valid = sharing.map_60_to_120(h, size120, size60, flow, grid60, grid120)
        shared60 = sharing.warp_features(logits120, coords, valid)
        logits60 = self.ffm60(light60, shared60)
        coords, valid = sharing.map_120_to_60(h, size120, size60, flow, grid120, grid60)
        shared120 = sharing.warp_features(logits60, coords, valid)
        fused = self.ffm120(logits120, shared120)
        out120 = torch.where(valid[None, None], fused, logits120)
        return {
            "logits120": out120,
            "logits60": logits60,
            "seg_logits120": logits120,
            "shared60": shared60,
            "shared120": shared120,
            "overlap120": valid.to(torch.uint8),
        }


def labels(logits: Tensor, height: int, width: int) -> Tensor:
    return labels_and_margin(logits, height, width)[0]


def labels_and_margin(logits: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Argmax of the upsampled logits (uint8 [H, W]) and its top-1 − top-2 margin (f32 [H, W])."""
    up = F.interpolate(logits, size=(height, width), mode="bilinear", align_corners=False)
    top = up[0].topk(2, dim=0).values
    return up[0].argmax(dim=0).to(torch.uint8), (top[0] - top[1]).contiguous()
