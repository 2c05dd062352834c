"""Golden fixtures for the Rust sharing-module parity test (`service/tests/models/sharing_parity.rs`).

Regenerate (from the repository root):

    cd train && python -m semshare_train.sharing_fixtures --out ../service/tests/fixtures/sharing

Everything is computed by `semshare_train.sharing` (numpy / grid_sample), independently of the Rust
code, from fixed seeds. Tensors are NHWC so the Rust test reads them as they are.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from . import sharing

SEED = 20261215
SIZE120 = (240, 152)  # (width, height)
SIZE60 = (200, 126)
GRID120 = (19, 30)  # (h, w): 1/8 of CAM-120
GRID60 = (16, 25)  # 1/8 of CAM-60
FLOW_GRID = (13, 20)  # 0.4 × 1/4 of CAM-60, roughly
CHANNELS = 6


def smooth_flow(gen: torch.Generator) -> torch.Tensor:
    """A smooth random flow (1, 2, h, w) of up to ~1.5 grid pixels: upsampled coarse noise."""
    coarse = torch.randn(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    fine = F.interpolate(coarse, size=FLOW_GRID, mode="bicubic", align_corners=True)
    return (fine / fine.abs().max() * 1.5).float()


def generate(out_dir: Path) -> None:
    gen = torch.Generator().manual_seed(SEED)
    h = sharing.homography_120_to_60(SIZE120, SIZE60)
    flow = smooth_flow(gen)
    feat120 = torch.randn(1, CHANNELS, *GRID120, generator=gen)
    feat60 = torch.randn(1, CHANNELS, *GRID60, generator=gen)
    tensors: dict[str, torch.Tensor] = {
        "homography": torch.from_numpy(h),
        "flow": flow[0].permute(1, 2, 0).contiguous(),
        "features120": feat120[0].permute(1, 2, 0).contiguous(),
        "features60": feat60[0].permute(1, 2, 0).contiguous(),
    }
    for tag, f in (("stage1", None), ("flow", flow)):
        c, v = sharing.map_60_to_120(h, SIZE120, SIZE60, f, GRID60, GRID120)
        tensors[f"{tag}.coords_60_to_120"] = c.float()
        tensors[f"{tag}.valid_60_to_120"] = v.to(torch.uint8)
        warped = sharing.warp_features(feat120, c, v)
        tensors[f"{tag}.warped_120_in_60"] = warped[0].permute(1, 2, 0).contiguous()
        c, v = sharing.map_120_to_60(h, SIZE120, SIZE60, f, GRID120, GRID60)
        tensors[f"{tag}.coords_120_to_60"] = c.float()
        tensors[f"{tag}.valid_120_to_60"] = v.to(torch.uint8)
        warped = sharing.warp_features(feat60, c, v)
        tensors[f"{tag}.warped_60_in_120"] = warped[0].permute(1, 2, 0).contiguous()
    out_dir.mkdir(parents=True, exist_ok=True)
    metadata = {
        "size120": f"{SIZE120[0]}x{SIZE120[1]}",
        "size60": f"{SIZE60[0]}x{SIZE60[1]}",
        "regenerate": "cd train && python -m semshare_train.sharing_fixtures --out ../service/tests/fixtures/sharing",
    }
    save_file(tensors, str(out_dir / "maps.safetensors"), metadata=metadata)
    valid = tensors["flow.valid_120_to_60"].float().mean().item()
    print(f"wrote {out_dir / 'maps.safetensors'}: {len(tensors)} tensors, CAM-120 overlap {valid:.1%}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    generate(args.out)


if __name__ == "__main__":
    main()
