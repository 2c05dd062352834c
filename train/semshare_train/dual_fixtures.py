"""Golden fixtures for the Rust dual-model parity test (`service/tests/models/dual_parity.rs`).

Regenerate (from the repository root; needs the lraspp and fusion fixtures first):

    cd train && python -m semshare_train.dual_fixtures --out ../service/tests/fixtures/dual

The models are assembled from committed weights: `seg.` is `fixtures/lraspp/weights.safetensors`,
`ffm60.` / `ffm120.` are `fixtures/fusion/weights_<type>`, the loosely coupled `flow.` is the lite
PWC-Net of `fixtures/pwcnet/lite_weights.safetensors`; only the tightly coupled `light.` and
`flow.` are new (`tightly_weights.safetensors`, random, f16). The Rust test assembles the same
dual-model files in memory. The authors' rig, CAM-120 152×240 and CAM-60 126×200 images.

- `expected_loosely_stage1_<type>`: stage I only (`semshare.flow = none`), each FFM type;
- `expected_loosely_pwc_residual`: with the lite PWC-Net (`semshare.flow = pwc`, scale 0.4: a
  128×64 network input, flow on a 32×16 grid), plus `net60`, `warped120` (stage I's images,
  NHWC) and `flow` (the grid's flow, NHWC);
- `expected_tightly_residual`: tightly coupled, plus `flow` (CAM-60's 1/4 grid) and
  `warped120_{2,3,4}` (the backbone's CAM-120 features on CAM-60's grids, NHWC).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from . import dual, sharing
from .ffm import FFM_TYPES, build_ffm
from .fixtures import ImageSpec, build_model, make_image, write_png
from .flow_fixtures import LITE, randomise
from .pwcnet import PwcNet

SIZE120 = (240, 152)  # (width, height)
SIZE60 = (200, 126)
IMAGE120 = ImageSpec(152, 240, "RGB", 11, False)
IMAGE60 = ImageSpec(126, 200, "RGB", 12, False)
CLASSES = 6


def nhwc(t: torch.Tensor) -> torch.Tensor:
    return t[0].permute(1, 2, 0).contiguous()


def to_unit(rgb) -> torch.Tensor:
    """u8 HxWx3 → RGB in [0, 1], NCHW f32, batch 1 (as torchvision's to_tensor)."""
    return torch.from_numpy(rgb).permute(2, 0, 1).contiguous().float().div(255).unsqueeze(0)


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
    img120, img60 = to_unit(rgb120), to_unit(rgb60)
    h = sharing.homography_120_to_60(SIZE120, SIZE60)

    def save(out: dict[str, torch.Tensor], name: str, base: torch.Tensor) -> None:
        tensors = {k: (nhwc(v) if v.dim() == 4 else v.contiguous()) for k, v in out.items()}
        for cam, (w, h_) in (("120", SIZE120), ("60", SIZE60)):
            tensors[f"labels{cam}"], tensors[f"margin{cam}"] = dual.labels_and_margin(out[f"logits{cam}"], h_, w)
        save_file(tensors, str(out_dir / f"{name}.safetensors"))
        changed = (tensors["labels120"] != dual.labels(base, SIZE120[1], SIZE120[0])).float().mean()
        extra = f", |flow| max {out['flow'].abs().max():.2f} grid px" if "flow" in out else ""
        print(f"{name}: overlap {out['overlap120'].float().mean():.1%}, fusion changed {changed:.1%} of CAM-120 labels{extra}")

    def ffms(kind: str) -> tuple[torch.nn.Module, torch.nn.Module]:
        weights = fixtures_dir / "fusion" / f"weights_{kind}.safetensors"
        ffm60 = build_ffm(kind, 40, CLASSES, 32).eval()
        ffm120 = build_ffm(kind, CLASSES, CLASSES, 32).eval()
        ffm60.load_state_dict(f32_state(weights, "ffm60."), strict=True)
        ffm120.load_state_dict(f32_state(weights, "ffm120."), strict=True)
        return ffm60, ffm120

    for kind in FFM_TYPES:
        model = dual.DualLoosely(seg, *ffms(kind)).eval()
        out = model(img120, img60, h)
        save(out, f"expected_loosely_stage1_{kind}", out["seg_logits120"])

    flow = PwcNet(LITE).eval()
    flow.load_state_dict(f32_state(fixtures_dir / "pwcnet" / "lite_weights.safetensors"), strict=True)
    model = dual.DualLoosely(seg, *ffms("residual"), flow=flow).eval()
    size60 = (img60.shape[3], img60.shape[2])
    net60, warped120 = dual.stage_one_images(img120, img60, h, dual.flow_net_size(size60))
    out = model(img120, img60, h)
    out["net60"], out["warped120"] = net60, warped120
    save(out, "expected_loosely_pwc_residual", out["seg_logits120"])

    gen = torch.Generator().manual_seed(20261215)
    light, tight = dual.LightPyramid().eval(), dual.TightFlow().eval()
    randomise(light, gen)
    randomise(tight, gen)
    state = {f"light.{k}": v.detach().half().contiguous() for k, v in light.state_dict().items()}
    state |= {f"flow.{k}": v.detach().half().contiguous() for k, v in tight.state_dict().items()}
    save_file(state, str(out_dir / "tightly_weights.safetensors"))
    model = dual.DualTightly(seg, light, tight, *ffms("residual")).eval()
    out = model(img120, img60, h)
    save(out, "expected_tightly_residual", out["seg_logits120"])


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
