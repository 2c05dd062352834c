"""PWC-Net with the canonical NVlabs weight names, configurable like the Rust `model::pwcnet`.

`PwcConfig.nvlabs()` (dense connections + context network, flow at 1/4) loads a state dict of
ptlflow's `pwcnet` unchanged and computes the same flow; `PwcConfig.lite()` is the reduced network
of the paper's authors (no dense connections, no context network). The layer names are the state
dict keys, so this file can be read side by side with `service/src/model/pwcnet/mod.rs`.

`ptlflow_pipeline` is ptlflow's input/output convention for `pwcnet`, written out: RGB images in
[0, 1] are flipped to BGR, resized (bilinear, align_corners=True) to the next multiple of 64, and
the 1/4-resolution flow is scaled by 20, upsampled ×4 and resized back with its u/v values
rescaled by the width/height ratios.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LEAKY_SLOPE = 0.1
MAX_DISPLACEMENT = 4
DIV_FLOW = 20.0
OUTPUT_STRIDE = 64


@dataclass(frozen=True)
class PwcConfig:
    """Architecture options; the defaults are NVlabs' PWC-Net-DC."""

    dense: bool = True
    context: bool = True
    finest_level: int = 2
    pyramid_channels: tuple[int, ...] = (16, 32, 64, 96, 128, 196)
    decoder_channels: tuple[int, ...] = (128, 128, 96, 64, 32)
    context_channels: tuple[int, ...] = (128, 128, 128, 96, 64, 32)

    @staticmethod
    def nvlabs() -> "PwcConfig":
        return PwcConfig()

    @staticmethod
    def lite() -> "PwcConfig":
        """The authors' reduced PWC-Net: no dense connections, no context network, flow at 1/4."""
        return PwcConfig(dense=False, context=False, pyramid_channels=(16, 32, 64, 96, 128, 192))


def conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """3×3 conv + LeakyReLU(0.1), as NVlabs' `conv` (the Sequential gives the `.0.` in the keys)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=True),
        nn.LeakyReLU(LEAKY_SLOPE),
    )


def predict_flow(cin: int) -> nn.Conv2d:
    return nn.Conv2d(cin, 2, 3, 1, 1, bias=True)


def deconv(cin: int, cout: int) -> nn.ConvTranspose2d:
    return nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=True)


def cost_volume(f1: Tensor, f2: Tensor) -> Tensor:
    """Channel-mean correlation for every displacement in [-4, 4]², zero outside the image, then
    LeakyReLU(0.1). Channel `(dy + 4)·9 + (dx + 4)` holds `mean_c f1[c, y, x] · f2[c, y+dy, x+dx]`."""
    d = MAX_DISPLACEMENT
    _, c, h, w = f1.shape
    padded = F.pad(f2, (d, d, d, d))
    out = [
        (f1 * padded[:, :, d + dy : d + dy + h, d + dx : d + dx + w]).sum(1, keepdim=True)
        for dy in range(-d, d + 1)
        for dx in range(-d, d + 1)
    ]
    return F.leaky_relu(torch.cat(out, 1) / c, LEAKY_SLOPE)


def warp(x: Tensor, flow: Tensor) -> Tensor:
    """Backward warp `x` by `flow` (pixels): bilinear, zeros outside, align_corners=True; pixels
    whose bilinear weights inside the image sum to less than 0.9999 are zeroed (NVlabs' mask)."""
    _, _, h, w = x.shape
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    gx = (xs.to(x.dtype) + flow[:, 0]) * 2.0 / max(w - 1, 1) - 1.0
    gy = (ys.to(x.dtype) + flow[:, 1]) * 2.0 / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], -1)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    mask = F.grid_sample(torch.ones_like(x[:, :1]), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out * (mask >= 0.9999).to(x.dtype)


@dataclass
class LevelChannels:
    """Channel bookkeeping of one decoder level."""

    input: int  # channels entering conv{l}_0
    convs: list[tuple[int, int]] = field(default_factory=list)  # (cin, cout) of conv{l}_0..4
    output: int = 0  # channels entering predict_flow{l} / upfeat{l} / dc_conv1


def level_channels(cfg: PwcConfig, level: int) -> LevelChannels:
    nd = (2 * MAX_DISPLACEMENT + 1) ** 2
    first = nd if level == 6 else nd + cfg.pyramid_channels[level - 1] + 4
    lc = LevelChannels(input=first)
    width = first
    for cout in cfg.decoder_channels:
        lc.convs.append((width, cout))
        width = width + cout if cfg.dense else cout
    lc.output = width
    return lc


class PwcNet(nn.Module):
    """PWC-Net; `forward(im1, im2)` takes the network's own input (N, 3, H, W), H and W
    multiples of 64, and returns the flow at level `finest_level` divided by 20 (the network's
    output, before any rescaling)."""

    def __init__(self, cfg: PwcConfig) -> None:
        super().__init__()
        assert 2 <= cfg.finest_level <= 6 and len(cfg.pyramid_channels) == 6
        assert len(cfg.decoder_channels) == 5 and len(cfg.context_channels) == 6
        self.cfg = cfg
        ch = (3, *cfg.pyramid_channels)
        for level in range(1, 7):
            cin, cout = ch[level - 1], ch[level]
            if level < 6:
                setattr(self, f"conv{level}a", conv(cin, cout, stride=2))
                setattr(self, f"conv{level}aa", conv(cout, cout))
            else:  # NVlabs names the stride-2 conv of level 6 `conv6aa`
                setattr(self, "conv6aa", conv(cin, cout, stride=2))
                setattr(self, "conv6a", conv(cout, cout))
            setattr(self, f"conv{level}b", conv(cout, cout))
        for level in range(6, cfg.finest_level - 1, -1):
            lc = level_channels(cfg, level)
            for i, (cin, cout) in enumerate(lc.convs):
                setattr(self, f"conv{level}_{i}", conv(cin, cout))
            setattr(self, f"predict_flow{level}", predict_flow(lc.output))
            if level > cfg.finest_level:
                setattr(self, f"deconv{level}", deconv(2, 2))
                setattr(self, f"upfeat{level}", deconv(lc.output, 2))
        if cfg.context:
            cin = level_channels(cfg, cfg.finest_level).output
            for i, (cout, dilation) in enumerate(zip(cfg.context_channels[:-1], (1, 2, 4, 8, 16, 1))):
                setattr(self, f"dc_conv{i + 1}", conv(cin, cout, dilation=dilation))
                cin = cout
            setattr(self, "dc_conv6", conv(cin, cfg.context_channels[-1]))
            setattr(self, "dc_conv7", predict_flow(cfg.context_channels[-1]))

    def pyramid(self, im: Tensor) -> list[Tensor]:
        """Features at levels 1..6 (index 0 = level 1)."""
        out = []
        x = im
        for level in range(1, 7):
            names = ("a", "aa", "b") if level < 6 else ("aa", "a", "b")
            for n in names:
                x = getattr(self, f"conv{level}{n}")(x)
            out.append(x)
        return out

    def decode(self, level: int, x: Tensor) -> Tensor:
        for i in range(5):
            y = getattr(self, f"conv{level}_{i}")(x)
            x = torch.cat((y, x), 1) if self.cfg.dense else y
        return x

    def forward(self, im1: Tensor, im2: Tensor, taps: dict[str, Tensor] | None = None) -> Tensor:
        p1, p2 = self.pyramid(im1), self.pyramid(im2)
        flow = up_flow = up_feat = None
        x = None
        for level in range(6, self.cfg.finest_level - 1, -1):
            c1, c2 = p1[level - 1], p2[level - 1]
            if level == 6:
                corr = cost_volume(c1, c2)
                x = corr
            else:
                corr = cost_volume(c1, warp(c2, up_flow * (DIV_FLOW / 2**level)))
                x = torch.cat((corr, c1, up_flow, up_feat), 1)
            x = self.decode(level, x)
            flow = getattr(self, f"predict_flow{level}")(x)
            if taps is not None:
                taps[f"corr{level}"] = corr
                taps[f"flow{level}"] = flow
                taps[f"c1_{level}"] = c1
            if level > self.cfg.finest_level:
                up_flow = getattr(self, f"deconv{level}")(flow)
                up_feat = getattr(self, f"upfeat{level}")(x)
        if self.cfg.context:
            y = x
            for i in range(1, 8):
                y = getattr(self, f"dc_conv{i}")(y)
            flow = flow + y
        return flow


def ptlflow_pipeline(model: PwcNet, img1: Tensor, img2: Tensor) -> Tensor:
    """ptlflow's `pwcnet` conventions around the network: `img1`, `img2` are (N, 3, H, W) RGB in
    [0, 1]; returns the flow (N, 2, H, W) in input pixels."""
    h, w = img1.shape[-2:]
    th, tw = -(-h // OUTPUT_STRIDE) * OUTPUT_STRIDE, -(-w // OUTPUT_STRIDE) * OUTPUT_STRIDE

    def prepare(img: Tensor) -> Tensor:
        bgr = torch.flip(img, [-3])
        return F.interpolate(bgr, size=(th, tw), mode="bilinear", align_corners=True)

    flow = model(prepare(img1), prepare(img2))
    scale = 2**model.cfg.finest_level
    flow = F.interpolate(flow * DIV_FLOW, scale_factor=scale, mode="bilinear", align_corners=True)
    flow = F.interpolate(flow, size=(h, w), mode="bilinear", align_corners=True)
    return torch.cat((flow[:, :1] * (float(w) / tw), flow[:, 1:] * (float(h) / th)), 1)
