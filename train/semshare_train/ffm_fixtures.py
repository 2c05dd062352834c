"""Golden fixtures for the Rust feature-fusion parity test (`service/tests/models/fusion_parity.rs`).

Regenerate (from the repository root):

    cd train && python -m semshare_train.ffm_fixtures --out ../service/tests/fixtures/fusion

Per FFM type, `weights_<type>.safetensors` holds an `ffm60.` module (CAM-60: own = 40 light-CNN
channels) and an `ffm120.` module (CAM-120: own = its 6 logits), random weights with randomised
batch-norm statistics, in eval mode; `io_<type>.safetensors` holds NHWC inputs and the f32 outputs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn

from .ffm import FFM_TYPES, build_ffm

SEED = 20261216
CLASSES = 6
C_OWN60 = 40
MID = 32
SIZE60 = (13, 17)  # (h, w)
SIZE120 = (11, 19)


def randomise(module: nn.Module, gen: torch.Generator) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            fan_in = m.in_channels * m.kernel_size[0] * m.kernel_size[1]
            m.weight.data = torch.randn(m.weight.shape, generator=gen) * (2.0 / fan_in) ** 0.5
            if m.bias is not None:
                m.bias.data = torch.randn(m.bias.shape, generator=gen) * 0.1
        elif isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.weight.data = 1.0 + 0.2 * torch.randn(n, generator=gen)
            m.bias.data = 0.1 * torch.randn(n, generator=gen)
            m.running_mean = 0.1 * torch.randn(n, generator=gen)
            m.running_var = 0.5 + torch.rand(n, generator=gen)


def nhwc(t: torch.Tensor) -> torch.Tensor:
    return t[0].permute(1, 2, 0).contiguous()


def generate(out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    for index, kind in enumerate(FFM_TYPES):
        gen = torch.Generator().manual_seed(SEED + index)
        ffm60 = build_ffm(kind, C_OWN60, CLASSES, MID).eval()
        ffm120 = build_ffm(kind, CLASSES, CLASSES, MID).eval()
        randomise(ffm60, gen)
        randomise(ffm120, gen)
        weights = {f"ffm60.{k}": v for k, v in ffm60.state_dict().items()}
        weights.update({f"ffm120.{k}": v for k, v in ffm120.state_dict().items()})
        weights = {k: v.contiguous() for k, v in weights.items()}
        save_file(weights, str(out_dir / f"weights_{kind}.safetensors"),
                  metadata={"ffm60": kind, "ffm120": kind})
        own60 = torch.randn(1, C_OWN60, *SIZE60, generator=gen)
        shared60 = torch.randn(1, CLASSES, *SIZE60, generator=gen)
        own120 = torch.randn(1, CLASSES, *SIZE120, generator=gen)
        shared120 = torch.randn(1, CLASSES, *SIZE120, generator=gen)
        with torch.no_grad():
            out60 = ffm60(own60, shared60)
            out120 = ffm120(own120, shared120)
        io = {"own60": own60, "shared60": shared60, "out60": out60,
              "own120": own120, "shared120": shared120, "out120": out120}
        save_file({k: nhwc(v) for k, v in io.items()}, str(out_dir / f"io_{kind}.safetensors"))
        params = sum(p.numel() for p in ffm60.parameters()) + sum(p.numel() for p in ffm120.parameters())
        print(f"{kind}: {params} parameters, |out60| max {out60.abs().max():.3f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    generate(args.out)


if __name__ == "__main__":
    main()
