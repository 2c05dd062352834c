"""Golden fixtures for the Rust dual-model parity test (`service/tests/dual_parity.rs`).

Regenerate (from the repository root; needs the lraspp and fusion fixtures first):

    cd train && python -m semshare_train.dual_fixtures --out ../service/tests/fixtures/dual

The model is assembled from committed weights, so no new weight file is stored: `seg.` is
`fixtures/lraspp/weights.safetensors`, `ffm60.` / `ffm120.` are `fixtures/fusion/weights_<type>`.
The Rust test assembles the same dual-model file in memory. Stage I only (`semshare.flow = none`),
the authors' rig, CAM-120 152×240 and CAM-60 126×200 images.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from . import dual, sharing
from .ffm import FFM_TYPES, build_ffm
from .fixtures import ImageSpec, build_model, make_image, to_input, write_png

SIZE120 = (240, 152)  # (width, height)
SIZE60 = (200, 126)
IMAGE120 = ImageSpec(152, 240, "RGB", 11, False)
IMAGE60 = ImageSpec(126, 200, "RGB", 12, False)
CLASSES = 6


def nhwc(t: torch.Tensor) -> torch.Tensor:
    return t[0].permute(1, 2, 0).contiguous()


def f32_state(path: Path, prefix: str = "") -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: (v.float() if v.is_floating_point() else v)
            for k, v in load_file(str(path)).items() if k.startswith(prefix)}


@torch.no_grad()
def generate(out_dir: Path, fixtures_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    seg = build_model()
    seg.load_state_dict(f32_state(fixtures_dir / "lraspp" / "weights.safetensors"), strict=True)
    rgb120, rgb60 = make_image(IMAGE120), make_image(IMAGE60)
    write_png(rgb120, "RGB", out_dir / "cam120.png")
    write_png(rgb60, "RGB", out_dir / "cam60.png")
    x120, x60 = to_input(rgb120, torch.float32), to_input(rgb60, torch.float32)
    h = sharing.homography_120_to_60(SIZE120, SIZE60)
    for kind in FFM_TYPES:
        weights = fixtures_dir / "fusion" / f"weights_{kind}.safetensors"
        ffm60 = build_ffm(kind, 40, CLASSES, 32).eval()
        ffm120 = build_ffm(kind, CLASSES, CLASSES, 32).eval()
        ffm60.load_state_dict(f32_state(weights, "ffm60."), strict=True)
        ffm120.load_state_dict(f32_state(weights, "ffm120."), strict=True)
        model = dual.DualLoosely(seg, ffm60, ffm120).eval()
        out = model(x120, x60, h, None)
        tensors = {k: (nhwc(v) if v.dim() == 4 else v.contiguous()) for k, v in out.items()}
        for cam, (w, h_) in (("120", SIZE120), ("60", SIZE60)):
            tensors[f"labels{cam}"], tensors[f"margin{cam}"] = dual.labels_and_margin(out[f"logits{cam}"], h_, w)
        save_file(tensors, str(out_dir / f"expected_loosely_stage1_{kind}.safetensors"))
        changed = (tensors["labels120"] != dual.labels(out["seg_logits120"], SIZE120[1], SIZE120[0])).float().mean()
        print(f"{kind}: overlap {out['overlap120'].float().mean():.1%}, fusion changed {changed:.1%} of CAM-120 labels")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--fixtures", type=Path, default=Path("../service/tests/fixtures"))
    args = parser.parse_args(argv)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    generate(args.out, args.fixtures)


if __name__ == "__main__":
    main()
