"""Architecture facts of torchvision's LR-ASPP MobileNetV3-Large, read off the live model.

Everything in the generated table comes from introspecting the installed torchvision modules
(not from a hand-written copy), so the README cannot drift from the code that made the fixtures.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torchvision
from torch import nn
from torchvision.models.mobilenetv3 import InvertedResidual
from torchvision.ops.misc import Conv2dNormActivation, SqueezeExcitation

if TYPE_CHECKING:
    from .fixtures import ImageSpec

REGEN = "cd train && python -m semshare_train.fixtures --out ../service/tests/fixtures/lraspp"


def act_name(block: nn.Module) -> str:
    for m in block.children():
        if isinstance(m, (nn.ReLU, nn.Hardswish)):
            return type(m).__name__
    return "none"


def conv_of(cna: Conv2dNormActivation) -> nn.Conv2d:
    conv = cna[0]
    assert isinstance(conv, nn.Conv2d)
    return conv


def bn_eps(cna: Conv2dNormActivation) -> float:
    bn = cna[1]
    assert isinstance(bn, nn.BatchNorm2d)
    return bn.eps


def stage_rows(backbone: nn.Module) -> list[dict[str, Any]]:
    """One dict per backbone.features index."""
    rows = []
    for name, m in backbone.items():
        if isinstance(m, Conv2dNormActivation):
            c = conv_of(m)
            rows.append(dict(idx=name, type="ConvBNAct", cin=c.in_channels, exp="-", cout=c.out_channels,
                             k=c.kernel_size[0], s=c.stride[0], d=c.dilation[0], p=c.padding[0],
                             se="-", act=act_name(m), res="no", eps=bn_eps(m)))
            continue
        assert isinstance(m, InvertedResidual)
        parts = list(m.block.children())
        se = [p for p in parts if isinstance(p, SqueezeExcitation)]
        cnas = [p for p in parts if isinstance(p, Conv2dNormActivation)]
        has_expand = len(cnas) == 3
        dw = cnas[1] if has_expand else cnas[0]
        dwc = conv_of(dw)
        assert dwc.groups == dwc.in_channels == dwc.out_channels
        assert act_name(cnas[-1]) == "none"
        se_txt = "-"
        if se:
            s = se[0]
            assert isinstance(s.activation, nn.ReLU) and isinstance(s.scale_activation, nn.Hardsigmoid)
            se_txt = f"{s.fc1.out_channels}"
        rows.append(dict(idx=name, type="InvRes" + ("" if has_expand else " (no expand)"),
                         cin=conv_of(cnas[0]).in_channels, exp=dwc.in_channels, cout=conv_of(cnas[-1]).out_channels,
                         k=dwc.kernel_size[0], s=dwc.stride[0], d=dwc.dilation[0], p=dwc.padding[0], se=se_txt,
                         act=act_name(dw), res="yes" if m.use_res_connect else "no",
                         eps=bn_eps(dw)))
    return rows


def stage_table(rows: list[dict[str, Any]], shapes: list[tuple[int, ...]]) -> str:
    head = ("| idx | type | in | exp | out | dw k | dw stride | dw dilation | dw pad | SE squeeze | act | "
            "residual | out shape (97x131 input) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| {r['idx']} | {r['type']} | {r['cin']} | {r['exp']} | {r['cout']} | {r['k']} | {r['s']} | {r['d']} | "
        f"{r['p']} | {r['se']} | {r['act']} | {r['res']} | {list(sh)} |\n" for r, sh in zip(rows, shapes))
    return head + body


def file_table(out_dir: Path) -> str:
    lines = ["| file | bytes |", "|---|---|"]
    for f in sorted(out_dir.iterdir()):
        if f.name != "README.md":
            lines.append(f"| `{f.name}` | {f.stat().st_size} |")
    return "\n".join(lines) + "\n"


def stats_table(stats: dict[str, dict[str, float]]) -> str:
    lines = ["| image | logits std | max abs logits | max abs(logits_f64 - logits) | pixels with margin < 1e-4 |",
             "|---|---|---|---|---|"]
    for name, s in stats.items():
        lines.append(f"| {name} | {s['logits_std']:.4g} | {s['logits_absmax']:.4g} | "
                     f"{s['max_abs_f64_minus_f32']:.3g} | {s['ties']} / {s['pixels']} |")
    return "\n".join(lines) + "\n"


def readme(model: nn.Module, stats: dict[str, dict[str, float]], stage_std: list[float],
           images: "tuple[ImageSpec, ...]", rgbs: dict[str, np.ndarray]) -> str:
    backbone = model.backbone
    rows = stage_rows(backbone)
    from .fixtures import FEATURES_IMAGE, run_stages, to_input  # local: avoid import cycle
    shapes = [tuple(t.shape) for t in run_stages(model, to_input(rgbs[FEATURES_IMAGE], torch.float32))]
    head = model.classifier
    eps_backbone = sorted({r["eps"] for r in rows})
    eps_head = head.cbr[1].eps
    low_name = [k for k, v in backbone.return_layers.items() if v == "low"][0]
    high_name = [k for k, v in backbone.return_layers.items() if v == "high"][0]
    n_nbt = sum(1 for k in model.state_dict() if k.endswith("num_batches_tracked"))
    out_dir_files = file_table(Path(__file__).resolve().parents[2] / "service/tests/fixtures/lraspp")
    img_lines = "\n".join(
        f"- `img_{s.name}.png`: height {s.height}, width {s.width}, {s.mode}"
        + (" (alpha = gradient 0..255; the network uses only R,G,B — alpha is dropped, not composited)"
           if s.mode == "RGBA" else "")
        for s in images)
    return f"""# LR-ASPP MobileNetV3-Large golden fixtures

Generated by `train/semshare_train/fixtures.py` with torch {torch.__version__}, torchvision
{torchvision.__version__} (pinned in `train/requirements.txt`), CPU, 1 thread,
`torch.use_deterministic_algorithms(True)`. Regenerate with (from the repo root):

    {REGEN}

Check the committed files still round-trip (strict reload of the weights + recompute, bit-exact):

    {REGEN} --verify

## Files

{out_dir_files}
- `weights.safetensors`: the state dict of
  `torchvision.models.segmentation.lraspp_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=6)`,
  exactly the keys of `model.state_dict()` (listed with dtype and shape in `keys.txt`, in state-dict order).
  Floating tensors are **F16** (every value was rounded through f16 before any expectation was computed, so
  widening to f32 is exact and *is* the model); the {n_nbt} `num_batches_tracked` buffers are **I64** scalars
  (shape `[]`, random values, unused in eval). Randomisation: BN weight ~ U(0.5,1.5), bias ~ N(0,0.1),
  running_mean ~ N(0,0.1), running_var ~ U(0.5,2.0); conv biases (SE fc1/fc2, head classifiers) ~ N(0,0.1);
  conv weights = torchvision's init, each rescaled in forward order (LSUV-style, on `img_97x131.png` and `img_604x960.png`, RMS pooled) so its
  output RMS is ~1. BN folding is therefore exercised with non-trivial statistics.
- `keys.txt`: `name dtype [shape]` per tensor of `weights.safetensors`.
{img_lines}
- `expected_<H>x<W>.safetensors`, per image (input = PNG pixels / 255, normalised with ImageNet mean
  (0.485, 0.456, 0.406) / std (0.229, 0.224, 0.225), NCHW, batch 1; computed in that order in f32:
  `x.float().div(255).sub(mean).div(std)`):
  - `logits` F32 `[1, 6, h8, w8]`: `model.classifier(model.backbone(x))`, the head output *before* the final
    upsample.
  - `labels` U8 `[H, W]`: argmax over classes of `model(x)["out"]` (the bilinearly upsampled logits; on ties
    torch returns the first maximal index).
  - `margin` F16 `[H, W]`: top-1 minus top-2 class score of `model(x)["out"]` (computed in f32, stored f16).
    Pixels with a tiny margin are near-ties where a correct implementation may legitimately pick another label.
  - `logits_f64` F32 `[1, 6, h8, w8]`: the same head output computed in float64 (`model.double()`, same weights,
    input built in f64 from the same pixels), then cast to f32. `|logits_f64 - logits|` is how far f32
    rounding alone moves the result: a Rust f32 implementation should be within a small multiple of it.
  - `low` F32 `[1, 40, h8, w8]` and `high` F32 `[1, 960, h16, w16]`: the backbone outputs
    (features.{low_name} and features.{high_name}); only for 97x131, 33x17 and 1x1 (not 604x960).
- `features_97x131.safetensors`: `features.0` … `features.16`, F32 NCHW, the output of every backbone stage
  for `img_97x131.png`, computed by running the IntermediateLayerGetter's modules one by one.

Spatial sizes: every conv uses padding `(k-1)//2*dilation`, so each stride-2 conv maps n -> ceil(n/2)
(= floor((n-1)/2)+1). 97x131 -> h8,w8 = 13x17, h16,w16 = 7x9; 33x17 -> 5x3 and 3x2; 604x960 -> 76x120 and 38x60;
1x1 -> 1x1 everywhere (1x1 works in torchvision; no minimum size problem).

## Stats

{stats_table(stats)}
Per-stage output std on 97x131 (features.0 … features.16):
{" ".join(f"{s:.3g}" for s in stage_std)}

## Architecture facts (verified against the installed torchvision source and the live model)

Backbone = `mobilenet_v3_large(dilated=True).features` wrapped in `IntermediateLayerGetter`
with `return_layers={{'{low_name}': 'low', '{high_name}': 'high'}}` (modules 0..16, the
classifier/avgpool of MobileNetV3 are dropped). "low" = output of features.{low_name} (40 ch, output stride 8),
"high" = output of features.{high_name} (960 ch, output stride 16). (stage_indices = [0, 2, 4, 7, 13, 16]
from `_is_cn` = config stride > 1; low = stage_indices[-4] = 4, high = stage_indices[-1] = 16.)

BN eps: backbone {eps_backbone} (`partial(nn.BatchNorm2d, eps=0.001, momentum=0.01)`); head `cbr` BN
eps = {eps_head} (plain `nn.BatchNorm2d`). Eval BN: `y = (x - running_mean) / sqrt(running_var + eps) * weight + bias`.
Convs followed by BN have **no bias**; SE fc1/fc2 and the two head classifier convs **have** a bias.

{stage_table(rows, shapes)}
- ConvBNAct = Conv2d -> BN -> act. `in/out` are the conv channels.
- InvRes block = [expand 1x1 conv (in->exp), BN, act] (omitted when exp == in, i.e. features.1) ->
  [depthwise kxk conv (groups = exp), stride/dilation/padding as in the table, BN, act] ->
  [SE, if listed] -> [project 1x1 conv (exp->out), BN, **no activation**] -> `+ input` if residual
  (residual iff stride == 1 and in == out). `act` = the activation of expand and depthwise.
- Dilated flag **is** used: features.13, 14, 15 have dilation 2 on the 5x5 depthwise (padding 4); features.13's
  config stride 2 is replaced by stride 1 (`stride = 1 if dilation > 1 else stride`), so the output stride stays
  16. features.13 has no residual (in 112 != out 160); 14 and 15 do.
- SE (`torchvision.ops.SqueezeExcitation`): `s = avgpool_global(x)` (mean over H,W) -> fc1 1x1 conv
  (exp -> squeeze, bias) -> **ReLU** -> fc2 1x1 conv (squeeze -> exp, bias) -> **Hardsigmoid**; out = `x * s`.
  squeeze = `_make_divisible(exp // 4, 8)`: 72->24, 120->32, 480->120, 672->168, 960->240.
- Hardswish(x) = x * relu6(x + 3) / 6; Hardsigmoid(x) = relu6(x + 3) / 6.

Head (`LRASPPHead`, inter_channels = 128, num_classes = 6), with `low`, `high` from the backbone:

    x = relu(bn_eps1e-5(conv1x1_nobias_960->128(high)))            # classifier.cbr.0 / cbr.1
    s = sigmoid(conv1x1_nobias_960->128(avgpool_global(high)))     # classifier.scale.1, plain Sigmoid (not hard)
    x = x * s
    x = interpolate(x, size=low.shape[-2:], mode="bilinear", align_corners=False)
    logits = conv1x1_bias_40->6(low) + conv1x1_bias_128->6(x)       # classifier.low_classifier, high_classifier
    out = interpolate(logits, size=input.shape[-2:], mode="bilinear", align_corners=False)

Bilinear, align_corners=False, `size=` given (no scale_factor): per axis `scale = in / out` (computed in the tensor's
dtype on CPU), `src = max(scale * (dst + 0.5) - 0.5, 0)`, `i0 = floor(src)`, `i1 = min(i0 + 1, in - 1)`,
`w1 = src - i0`, `w0 = 1 - w1`. Note the scales are non-integer here (7->13, 9->17, 13->97, ...).
Checked numerically: doing the scale/src arithmetic in **f32** reproduces torch's f32 CPU bilinear to <= 6e-7
on every size pair used here; doing it in f64 instead gives up to 3e-5 difference on 76x120 -> 604x960, and for
13 -> 97 picks a different `i0` where `src` is an exact integer in real arithmetic (f32 rounding lands just below
it: `i0 = k-1, w1 ~ 1` instead of `i0 = k, w1 = 0`; same value up to rounding).
"""
