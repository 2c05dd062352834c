"""Random-weight dual models of every mode, for benchmarks, plus their parameters and FLOPs.

    cd train && python -m semshare_train.bench_models --out ../target/bench-models

writes `baseline.safetensors`, `loosely_stage1.safetensors` (homography only),
`loosely_pwc.safetensors` (lite PWC-Net at 0.4×) and `tightly.safetensors`, each a complete dual
model file the daemon loads (`semshared serve --weights`, `semshared infer --weights --pair`),
with the residual fusion modules, f16 storage; and prints the Table II columns (parameters and
GFLOPs per pair at 960×604 and 1920×1208, both cameras the same size) as a markdown table.

FLOPs = 2 × multiply-accumulates of every convolution, transposed convolution, linear layer and
cost volume (the PWC cost volume: 81 displacements × channels per pixel), counted with forward
hooks on the PyTorch reference of each model while it runs a pair; activations, pooling, warps,
resizes and the final upsample + argmax are not counted (the convention of the peers tool, which
gives 8.74 GFLOP for the segmentation network at 960×604).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn

from . import dual, pwcnet, sharing
from .ffm import build_ffm
from .fixtures import build_model
from .flow_fixtures import randomise

CLASSES = 6
SIZES = ((960, 604), (1920, 1208))


class FlopCounter:
    """2 × MACs of convs, transposed convs and linear layers, by forward hooks."""

    def __init__(self, model: nn.Module) -> None:
        self.flops = 0
        self.handles = [m.register_forward_hook(self.hook) for m in model.modules()
                        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear))]

    def hook(self, module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        if isinstance(module, nn.Conv2d):
            kh, kw = module.kernel_size
            self.flops += 2 * output.numel() * (module.in_channels // module.groups) * kh * kw
        elif isinstance(module, nn.ConvTranspose2d):
            kh, kw = module.kernel_size
            self.flops += 2 * inputs[0].numel() * (module.out_channels // module.groups) * kh * kw
        else:
            self.flops += 2 * inputs[0].numel() // inputs[0].shape[-1] * module.in_features * module.out_features

    def close(self) -> None:
        for h in self.handles:
            h.remove()


def count_cost_volumes() -> tuple[list[int], object]:
    """Patches `pwcnet.cost_volume` (and its import in `dual`) to count 2 · 81 · C per pixel."""
    counted = [0]
    original = pwcnet.cost_volume

    def counting(f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        _, c, h, w = f1.shape
        counted[0] += 2 * 81 * c * h * w
        return original(f1, f2)

    pwcnet.cost_volume = counting
    dual.cost_volume = counting
    return counted, original


def restore_cost_volume(original) -> None:
    pwcnet.cost_volume = original
    dual.cost_volume = original


def random_models(gen: torch.Generator) -> dict[str, tuple[nn.Module, dict[str, str]]]:
    seg = build_model().eval()
    ffm60 = build_ffm("residual", 40, CLASSES, 32).eval()
    ffm120 = build_ffm("residual", CLASSES, CLASSES, 32).eval()
    flow = pwcnet.PwcNet(pwcnet.PwcConfig.lite()).eval()
    light, tight = dual.LightPyramid().eval(), dual.TightFlow().eval()
    for m in (flow, light, tight):
        randomise(m, gen)
    base = {"semshare.classes": str(CLASSES)}
    ffms = {"semshare.ffm60": "residual", "semshare.ffm120": "residual"}
    return {
        "baseline": (dual.DualLoosely(seg, ffm60, ffm120), base | {"semshare.mode": "baseline"}),
        "loosely_stage1": (dual.DualLoosely(seg, ffm60, ffm120),
                           base | ffms | {"semshare.mode": "loosely", "semshare.flow": "none"}),
        "loosely_pwc": (dual.DualLoosely(seg, ffm60, ffm120, flow=flow),
                        base | ffms | {"semshare.mode": "loosely", "semshare.flow": "pwc",
                                       "semshare.flow_scale": str(dual.FLOW_SCALE)}),
        "tightly": (dual.DualTightly(seg, light, tight, ffm60, ffm120),
                    base | ffms | {"semshare.mode": "tightly", "semshare.flow": "tight"}),
    }


def state_of(name: str, model: nn.Module) -> dict[str, torch.Tensor]:
    """The dual file's tensors: `seg.` always; the rest as the mode uses them."""
    state = {f"seg.{k}": v for k, v in model.seg.state_dict().items()}
    if name != "baseline":
        state |= {f"ffm60.{k}": v for k, v in model.ffm60.state_dict().items()}
        state |= {f"ffm120.{k}": v for k, v in model.ffm120.state_dict().items()}
    if name == "loosely_pwc":
        state |= {f"flow.{k}": v for k, v in model.flow.state_dict().items()}
    if name == "tightly":
        state |= {f"light.{k}": v for k, v in model.light.state_dict().items()}
        state |= {f"flow.{k}": v for k, v in model.flow.state_dict().items()}
    return {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in state.items()
            if not k.endswith("num_batches_tracked")}


@torch.no_grad()
def pair_flops(name: str, model: nn.Module, size: tuple[int, int]) -> int:
    w, h = size
    img = torch.rand(1, 3, h, w)
    hom = sharing.homography_120_to_60(size, size)
    counter = FlopCounter(model)
    counted, original = count_cost_volumes()
    try:
        if name == "baseline":
            model.seg(dual.normalize(img))
            model.seg(dual.normalize(img))
        else:
            model(img, img, hom)
    finally:
        restore_cost_volume(original)
        counter.close()
    return counter.flops + counted[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--json", type=Path, help="also write the numbers as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    models = random_models(torch.Generator().manual_seed(7))
    rows, numbers = [], {}
    for name, (model, meta) in models.items():
        model.eval()
        state = state_of(name, model)
        save_file(state, str(args.out / f"{name}.safetensors"), metadata=meta)
        params = sum(v.numel() for k, v in state.items() if not k.endswith(("running_mean", "running_var")))
        flops = [pair_flops(name, model, size) for size in SIZES]
        numbers[name] = {"params": params, "gflops_pair": {f"{w}x{h}": f / 1e9 for (w, h), f in zip(SIZES, flops)}}
        rows.append(f"| {name} | {params / 1e6:.2f} M | {flops[0] / 1e9:.2f} | {flops[1] / 1e9:.2f} |")
        print(f"{name}: wrote {args.out / (name + '.safetensors')}", flush=True)
    print("\n| model | parameters | GFLOP / pair 960×604 | GFLOP / pair 1920×1208 |")
    print("|---|---:|---:|---:|")
    print("\n".join(rows))
    if args.json:
        args.json.write_text(json.dumps(numbers, indent=2))


if __name__ == "__main__":
    main()
