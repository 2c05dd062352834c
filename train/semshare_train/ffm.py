"""The paper's three feature fusion modules (Fig. 4), with the state-dict names the Rust side
loads (`service/src/model/fusion.rs`).

Each module fuses a branch's own features (`own`, `c_own` channels) with the semantics shared
from the other camera (`shared`, `classes` channels: warped logits), both at the same resolution,
and returns `classes` logits:

- basic:      `conv(cat(own, shared))`, a 1×1 conv with bias;
- residual:   `y = relu(bn(conv3×3(cat(own, shared))))` (`conv1.0`, `conv1.1`),
              `r = relu(y + bn(conv3×3(y)))` (`conv2.0`, `conv2.1`), `classifier(r)` (1×1, bias);
- bottleneck: `s = reshape(own) + shared` (`reshape`: 1×1 with bias, only when
              `c_own != classes`), `e = relu(bn(conv1×1(s)))` (`expand`),
              `d = relu(bn(conv3×3(e)))` (`conv`), `relu(s + bn(conv1×1(d)))` (`project`).

Convolutions inside conv+BN pairs have no bias; every BN uses PyTorch's default eps 1e-5.
"""

from __future__ import annotations

import torch
from torch import nn, Tensor

FFM_TYPES = ("basic", "residual", "bottleneck")


def conv_bn(cin: int, cout: int, k: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout))


class FfmBasic(nn.Module):
    def __init__(self, c_own: int, classes: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_own + classes, classes, 1)

    def forward(self, own: Tensor, shared: Tensor) -> Tensor:
        return self.conv(torch.cat([own, shared], dim=1))


class FfmResidual(nn.Module):
    #: The state-dict key (under the module's prefix) whose first dimension is `mid`.
    MID_KEY = "conv1.0.weight"

    def __init__(self, c_own: int, classes: int, mid: int) -> None:
        super().__init__()
        self.conv1 = conv_bn(c_own + classes, mid, 3)
        self.conv2 = conv_bn(mid, mid, 3)
        self.classifier = nn.Conv2d(mid, classes, 1)

    def forward(self, own: Tensor, shared: Tensor) -> Tensor:
        y = torch.relu(self.conv1(torch.cat([own, shared], dim=1)))
        return self.classifier(torch.relu(y + self.conv2(y)))


class FfmBottleneck(nn.Module):
    #: The state-dict key (under the module's prefix) whose first dimension is `mid`.
    MID_KEY = "expand.0.weight"

    def __init__(self, c_own: int, classes: int, mid: int) -> None:
        super().__init__()
        self.reshape = nn.Conv2d(c_own, classes, 1) if c_own != classes else None
        self.expand = conv_bn(classes, mid, 1)
        self.conv = conv_bn(mid, mid, 3)
        self.project = conv_bn(mid, classes, 1)

    def forward(self, own: Tensor, shared: Tensor) -> Tensor:
        s = (self.reshape(own) if self.reshape is not None else own) + shared
        d = torch.relu(self.conv(torch.relu(self.expand(s))))
        return torch.relu(s + self.project(d))


def ffm_mid(kind: str, state_dict: dict[str, Tensor], prefix: str = "") -> int:
    """The hidden channels (`mid`) of an FFM of `kind` from its tensors under `prefix` (the
    first dimension of the module's `MID_KEY`); 0 for a basic FFM, which has none."""
    if kind not in FFM_TYPES:
        raise ValueError(f"unknown FFM type {kind!r}; expected one of {FFM_TYPES}")
    if kind == "basic":
        return 0
    module = FfmResidual if kind == "residual" else FfmBottleneck
    key = prefix + module.MID_KEY
    if key not in state_dict:
        raise ValueError(f"a {kind} FFM needs `{key}`, which the state dict lacks")
    return int(state_dict[key].shape[0])


def build_ffm(kind: str, c_own: int, classes: int, mid: int) -> nn.Module:
    if kind == "basic":
        return FfmBasic(c_own, classes)
    if kind == "residual":
        return FfmResidual(c_own, classes, mid)
    if kind == "bottleneck":
        return FfmBottleneck(c_own, classes, mid)
    raise ValueError(f"unknown FFM type {kind!r}; expected one of {FFM_TYPES}")
