"""Golden fixtures for the Rust LR-ASPP (torchvision `lraspp_mobilenet_v3_large`) parity tests.

Regenerate (from the repository root):

    cd train && python -m semshare_train.fixtures --out ../service/tests/fixtures/lraspp

Check that the committed files round-trip (strict reload + recompute, bit-exact):

    cd train && python -m semshare_train.fixtures --out ../service/tests/fixtures/lraspp --verify

Everything is deterministic: fixed seeds, one CPU thread, deterministic algorithms.
"""

from __future__ import annotations

import argparse
import copy
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file
from torch import nn, Tensor
from torchvision.models.segmentation import lraspp_mobilenet_v3_large
from torchvision.models.segmentation.lraspp import LRASPP

from . import arch

NUM_CLASSES = 6
SEED = 20240611
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
WEIGHTS_FILE = "weights.safetensors"
FEATURES_IMAGE = "97x131"
CALIBRATION_IMAGES = ("97x131", "604x960")
NOISE_LEVELS = 3.0  # per-pixel noise std, in 0..255 levels
TIE_MARGIN = 1e-4


@dataclass(frozen=True)
class ImageSpec:
    """One procedural test image: size and PNG mode."""

    height: int
    width: int
    mode: str  # "RGB" or "RGBA"
    seed: int
    with_low_high: bool

    @property
    def name(self) -> str:
        return f"{self.height}x{self.width}"


IMAGES: tuple[ImageSpec, ...] = (
    ImageSpec(97, 131, "RGB", 1, True),
    ImageSpec(33, 17, "RGBA", 2, True),
    ImageSpec(1, 1, "RGB", 3, True),
    ImageSpec(604, 960, "RGB", 4, False),
)


# --------------------------------------------------------------------------- setup


def set_determinism() -> None:
    """Single thread, fixed seeds, deterministic kernels."""
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    random.seed(SEED)
    np.random.seed(SEED)
    torch.manual_seed(SEED)


def build_model() -> LRASPP:
    """The architecture under test, untrained, in eval mode."""
    return lraspp_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=NUM_CLASSES).eval()


# --------------------------------------------------------------------------- images


def make_image(spec: ImageSpec) -> np.ndarray:
    """Smooth colour gradients + Gaussian blobs + per-pixel noise, stretched to 0..255, uint8 HxWxC."""
    rng = np.random.default_rng(SEED + spec.seed)
    h, w = spec.height, spec.width
    yy, xx = np.meshgrid(np.linspace(0.0, 1.0, h), np.linspace(0.0, 1.0, w), indexing="ij")
    channels = []
    for _ in range(3):
        a, b, c = rng.uniform(-1.0, 1.0, size=3)
        base = a * xx + b * yy + c * np.sin(2 * np.pi * (xx * rng.uniform(0.5, 2) + yy * rng.uniform(0.5, 2)))
        channels.append(base)
    img = np.stack(channels, axis=-1)
    for _ in range(6):  # coloured blobs
        cy, cx = rng.uniform(0, 1, size=2)
        r = rng.uniform(0.05, 0.25)
        blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r))
        img += blob[..., None] * rng.uniform(-1.5, 1.5, size=3)
    lo = img.min(axis=(0, 1), keepdims=True)
    hi = img.max(axis=(0, 1), keepdims=True)
    img = (img - lo) / np.maximum(hi - lo, 1e-12) * 255.0  # every channel spans 0..255
    img += rng.normal(0.0, NOISE_LEVELS, size=img.shape)  # per-pixel noise (clipped below)
    if h * w == 1:  # a single pixel cannot span 0..255; pick a mid-range colour
        img = rng.uniform(0, 255, size=(1, 1, 3))
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if spec.mode == "RGBA":
        alpha = np.clip(np.rint(255 * (0.5 * xx + 0.5 * yy)), 0, 255).astype(np.uint8)
        return np.concatenate([rgb, alpha[..., None]], axis=-1)
    return rgb


def write_png(arr: np.ndarray, mode: str, path: Path) -> None:
    Image.fromarray(arr, mode=mode).save(path, format="PNG", optimize=True)


def read_rgb(path: Path) -> np.ndarray:
    """Decode a PNG to uint8 HxWx3: alpha (if any) is dropped, not composited."""
    arr = np.array(Image.open(path))
    assert arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] in (3, 4), arr.shape
    return np.ascontiguousarray(arr[..., :3])


def to_input(rgb: np.ndarray, dtype: torch.dtype) -> Tensor:
    """Exactly torchvision's to_tensor + Normalize: (u8 / 255 - mean) / std, NCHW, batch 1."""
    x = torch.from_numpy(rgb).permute(2, 0, 1).contiguous().to(dtype).div(255)
    mean = torch.tensor(IMAGENET_MEAN, dtype=dtype).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=dtype).view(3, 1, 1)
    return x.sub(mean).div(std).unsqueeze(0)


# --------------------------------------------------------------------------- weights


def randomise_bn(model: nn.Module, gen: torch.Generator) -> None:
    """BN weight ~ U(0.5,1.5), bias ~ N(0,0.1), running_mean ~ N(0,0.1), running_var ~ U(0.5,2)."""
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
            m.bias.copy_(torch.randn(n, generator=gen) * 0.1)
            m.running_mean.copy_(torch.randn(n, generator=gen) * 0.1)
            m.running_var.copy_(torch.rand(n, generator=gen) * 1.5 + 0.5)
            m.num_batches_tracked.fill_(int(torch.randint(0, 10_000, (1,), generator=gen)))


def randomise_conv_bias(model: nn.Module, gen: torch.Generator) -> None:
    """Every conv bias (SE fc1/fc2, head classifiers) ~ N(0, 0.1)."""
    for m in model.modules():
        if isinstance(m, nn.Conv2d) and m.bias is not None:
            m.bias.copy_(torch.randn(m.bias.shape, generator=gen) * 0.1)


def rescale_convs(model: nn.Module, xs: list[Tensor], passes: int = 2) -> None:
    """LSUV-style: in forward order, scale each conv weight so its output std, pooled over `xs`, is ~1.

    Keeps activations O(1) through the whole network (the default kaiming fan_out init makes
    depthwise outputs vanish, and the randomised BN running stats do not renormalise).
    """
    convs = [m for m in model.modules() if isinstance(m, nn.Conv2d)]
    for _ in range(passes):
        for conv in convs:
            captured: list[Tensor] = []
            handle = conv.register_forward_hook(lambda _m, _i, out: captured.append(out.detach()))
            for x in xs:
                model(x)
            handle.remove()
            bias = conv.bias.view(1, -1, 1, 1) if conv.bias is not None else 0.0
            var = sum(float((out - bias).pow(2).mean()) for out in captured) / len(captured)
            conv.weight.mul_(1.0 / max(var ** 0.5, 1e-6))


def round_to_f16(model: nn.Module) -> None:
    """Round every floating parameter/buffer through float16 so f16 storage is exact."""
    for t in list(model.parameters()) + list(model.buffers()):
        if t.is_floating_point():
            t.copy_(t.half().float())


@torch.no_grad()
def make_weights(calib_rgbs: list[np.ndarray]) -> LRASPP:
    set_determinism()
    model = build_model()
    gen = torch.Generator().manual_seed(SEED)
    randomise_bn(model, gen)
    randomise_conv_bias(model, gen)
    rescale_convs(model, [to_input(rgb, torch.float32) for rgb in calib_rgbs])
    round_to_f16(model)
    return model


def save_weights(model: nn.Module, path: Path) -> None:
    sd = {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in model.state_dict().items()}
    save_file(sd, str(path), metadata={"format": "pt", "arch": "torchvision lraspp_mobilenet_v3_large",
                                       "num_classes": str(NUM_CLASSES)})


def load_weights(path: Path) -> LRASPP:
    """Fresh model, strict load of the f16 file (floats widened to f32 exactly)."""
    model = build_model()
    sd = {k: (v.float() if v.is_floating_point() else v) for k, v in load_file(str(path)).items()}
    model.load_state_dict(sd, strict=True)
    return model


def write_keys(path: Path, weights: Path) -> None:
    sd = load_file(str(weights))
    order = list(build_model().state_dict().keys())
    assert list(sorted(order)) == list(sorted(sd.keys()))
    dt = {torch.float16: "F16", torch.int64: "I64"}
    lines = [f"{k} {dt[sd[k].dtype]} [{','.join(str(d) for d in sd[k].shape)}]" for k in order]
    path.write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------- expectations


@torch.no_grad()
def run_stages(model: LRASPP, x: Tensor) -> list[Tensor]:
    """Output of every backbone module backbone.0 .. backbone.16, run one by one."""
    outs = []
    for _name, module in model.backbone.items():
        x = module(x)
        outs.append(x.clone())
    return outs


def top2_margin(out: Tensor) -> tuple[Tensor, Tensor]:
    """(argmax over classes as uint8 [H,W], top1 - top2 as float32 [H,W]) of out [1,C,H,W]."""
    labels = out[0].argmax(dim=0).to(torch.uint8)
    top = out[0].topk(2, dim=0).values
    return labels, top[0] - top[1]


@torch.no_grad()
def expectations(model32: LRASPP, model64: LRASPP, rgb: np.ndarray, with_low_high: bool) -> dict[str, Tensor]:
    x32 = to_input(rgb, torch.float32)
    feats = model32.backbone(x32)
    logits = model32.classifier(feats)
    out = model32(x32)["out"]
    labels, margin = top2_margin(out)
    logits64 = model64.classifier(model64.backbone(to_input(rgb, torch.float64)))
    res = {
        "logits": logits,
        "labels": labels,
        "margin": margin.half(),
        "logits_f64": logits64.float(),
    }
    if with_low_high:
        res["low"] = feats["low"]
        res["high"] = feats["high"]
    return {k: v.contiguous() for k, v in res.items()}


def stats_for(exp: dict[str, Tensor], margin32: Tensor) -> dict[str, float]:
    return {
        "logits_std": float(exp["logits"].std()) if exp["logits"].numel() > 1 else float("nan"),
        "logits_absmax": float(exp["logits"].abs().max()),
        "max_abs_f64_minus_f32": float((exp["logits_f64"].double() - exp["logits"].double()).abs().max()),
        "ties": int((margin32 < TIE_MARGIN).sum()),
        "pixels": int(margin32.numel()),
    }


# --------------------------------------------------------------------------- driver


def generate(out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    for spec in IMAGES:
        write_png(make_image(spec), spec.mode, out_dir / f"img_{spec.name}.png")
    rgbs = {spec.name: read_rgb(out_dir / f"img_{spec.name}.png") for spec in IMAGES}

    model = make_weights([rgbs[name] for name in CALIBRATION_IMAGES])
    save_weights(model, out_dir / WEIGHTS_FILE)
    write_keys(out_dir / "keys.txt", out_dir / WEIGHTS_FILE)
    set_determinism()
    model = load_weights(out_dir / WEIGHTS_FILE)  # expectations come from the file, not memory
    model64 = copy.deepcopy(model).double()

    all_stats: dict[str, dict[str, float]] = {}
    for spec in IMAGES:
        exp = expectations(model, model64, rgbs[spec.name], spec.with_low_high)
        _, margin32 = top2_margin(model(to_input(rgbs[spec.name], torch.float32))["out"])
        save_file(exp, str(out_dir / f"expected_{spec.name}.safetensors"))
        all_stats[spec.name] = stats_for(exp, margin32)
        print(spec.name, {k: tuple(v.shape) for k, v in exp.items()}, all_stats[spec.name])

    stages = run_stages(model, to_input(rgbs[FEATURES_IMAGE], torch.float32))
    exp = load_file(str(out_dir / f"expected_{FEATURES_IMAGE}.safetensors"))
    assert torch.equal(stages[4], exp["low"]) and torch.equal(stages[16], exp["high"])
    save_file({f"features.{i}": t.contiguous() for i, t in enumerate(stages)},
              str(out_dir / f"features_{FEATURES_IMAGE}.safetensors"))
    stage_std = [float(t.std()) for t in stages]
    print("stage std:", " ".join(f"{s:.3g}" for s in stage_std))

    (out_dir / "README.md").write_text(arch.readme(model, all_stats, stage_std, IMAGES, rgbs))
    verify(out_dir)


@torch.no_grad()
def verify(out_dir: Path) -> None:
    """Strict reload of weights.safetensors into a fresh model; recompute and compare bit-exactly."""
    set_determinism()
    model = load_weights(out_dir / WEIGHTS_FILE)
    model64 = copy.deepcopy(model).double()
    for spec in IMAGES:
        if spec.name == "604x960":
            continue  # the big one is covered by generate(); keep --verify quick
        rgb = read_rgb(out_dir / f"img_{spec.name}.png")
        assert (rgb == make_image(spec)[..., :3]).all(), f"PNG {spec.name} does not match its generator"
        got = expectations(model, model64, rgb, spec.with_low_high)
        want = load_file(str(out_dir / f"expected_{spec.name}.safetensors"))
        assert got.keys() == want.keys(), (got.keys(), want.keys())
        for k in want:
            assert got[k].dtype == want[k].dtype and torch.equal(got[k], want[k]), f"{spec.name}/{k} differs"
    stages = run_stages(model, to_input(read_rgb(out_dir / f"img_{FEATURES_IMAGE}.png"), torch.float32))
    feats = load_file(str(out_dir / f"features_{FEATURES_IMAGE}.safetensors"))
    assert all(torch.equal(stages[i], feats[f"features.{i}"]) for i in range(len(stages)))
    print(f"verify OK: {out_dir} round-trips bit-exactly")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="fixtures directory")
    p.add_argument("--verify", action="store_true", help="only check existing fixtures round-trip")
    args = p.parse_args(argv)
    if args.verify:
        verify(args.out)
    else:
        generate(args.out)


if __name__ == "__main__":
    main()
