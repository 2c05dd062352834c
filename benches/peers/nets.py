"""The networks, their weights for the engine, their ONNX files for the peers, and the inputs.

LR-ASPP: torchvision's `lraspp_mobilenet_v3_large(num_classes=6)`, seeded random weights made
as the engine's golden fixtures make them (`train/semshare_train/fixtures.py`: random batch-norm
statistics and conv biases, each conv rescaled so its output has unit variance), so activations
stay O(1) through the network — no vanishing values, no denormals to slow anyone down.
PWC-Net: the project's PyTorch PWC-Net with NVlabs' names (`train/semshare_train/pwcnet.py`,
the configuration `semshared infer --model pwcnet` detects from the keys), weights as in
`train/semshare_train/flow_fixtures.py`; the exported graph is ptlflow's whole pipeline around
it (RGB in [0, 1] → flow in pixels at the input size), which is what the engine times.
The same state dict goes to the engine (safetensors, f32) and into the ONNX file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "train"))

from semshare_train import fixtures as seg_fixtures  # noqa: E402
from semshare_train import flow_fixtures  # noqa: E402
from semshare_train.pwcnet import PwcConfig, PwcNet, ptlflow_pipeline  # noqa: E402

SEED = 20261217
NUM_CLASSES = 6
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


# --------------------------------------------------------------------------- inputs


def test_image(height: int, width: int, seed: int) -> np.ndarray:
    """A deterministic H×W×3 u8 scene: colour gradients, a few discs, per-pixel noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.stack(
        [255 * x / max(width - 1, 1), 255 * y / max(height - 1, 1), 128 + 100 * np.sin(x / 37 + y / 23)],
        axis=-1,
    )
    for _ in range(12):
        cy, cx = rng.uniform(0, height), rng.uniform(0, width)
        r = rng.uniform(0.03, 0.15) * min(height, width)
        img[(y - cy) ** 2 + (x - cx) ** 2 < r * r] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def shifted(img: np.ndarray, seed: int) -> np.ndarray:
    """The second frame of a pair: moved 3 px right and 2 px down, fresh noise."""
    rng = np.random.default_rng(seed)
    moved = np.roll(img, shift=(2, 3), axis=(0, 1)).astype(np.float32) + rng.normal(0, 3, img.shape)
    return np.clip(moved, 0, 255).astype(np.uint8)


def write_png(rgb: np.ndarray, path: Path) -> None:
    Image.fromarray(rgb, mode="RGB").save(path, format="PNG")


def normalised(rgb: np.ndarray) -> np.ndarray:
    """What the engine's stem computes from the u8 image: NCHW f32, ImageNet-normalised."""
    x = (rgb.astype(np.float32) / 255.0 - MEAN) / STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def unit_rgb(rgb: np.ndarray) -> np.ndarray:
    """NCHW f32 RGB in [0, 1] (PWC-Net's input in ptlflow's convention)."""
    return np.ascontiguousarray((rgb.astype(np.float32) / 255.0).transpose(2, 0, 1)[None])


# --------------------------------------------------------------------------- networks


class SegLogits(torch.nn.Module):
    """torchvision's LR-ASPP returning its `out` tensor (full-resolution logits)."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)["out"]


class FlowPipeline(torch.nn.Module):
    """ptlflow's `pwcnet` convention around the project's PWC-Net: RGB [0, 1] pair → flow (px)."""

    def __init__(self, net: PwcNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return ptlflow_pipeline(self.net, a, b)


@torch.no_grad()
def lraspp() -> torch.nn.Module:
    torch.manual_seed(SEED)
    net = seg_fixtures.build_model()  # lraspp_mobilenet_v3_large(weights=None, ..., num_classes=6)
    gen = torch.Generator().manual_seed(SEED)
    seg_fixtures.randomise_bn(net, gen)
    seg_fixtures.randomise_conv_bias(net, gen)
    calib = [torch.from_numpy(normalised(test_image(120, 192, SEED)))]
    seg_fixtures.rescale_convs(net, calib)
    return net.eval()


@torch.no_grad()
def pwcnet() -> PwcNet:
    torch.manual_seed(SEED)
    net = PwcNet(PwcConfig.nvlabs())
    flow_fixtures.randomise(net, torch.Generator().manual_seed(SEED))
    return net.eval()


def save_weights(net: torch.nn.Module, path: Path, arch: str) -> None:
    """The state dict as the engine reads it: PyTorch's names, floats as f32."""
    state = {
        k: (v.float() if v.is_floating_point() else v).contiguous() for k, v in net.state_dict().items()
    }
    save_file(state, str(path), metadata={"format": "pt", "arch": arch})


def export_onnx(model: torch.nn.Module, inputs: tuple[torch.Tensor, ...], path: Path,
                input_names: list[str], output_names: list[str], log) -> str:
    """Static-shape ONNX; torch's dynamo exporter first, the TorchScript one if it fails."""
    import onnx

    errors = []
    for dynamo, opset in ((True, 18), (False, 17)):
        try:
            torch.onnx.export(model, inputs, str(path), input_names=input_names,
                              output_names=output_names, opset_version=opset, dynamo=dynamo,
                              external_data=False)
            onnx.checker.check_model(str(path))
            return f"{'dynamo' if dynamo else 'torchscript'} exporter, opset {opset}"
        except Exception as err:  # noqa: BLE001 - any exporter failure: try the other one
            errors.append(f"dynamo={dynamo}: {type(err).__name__}: {str(err)[:300]}")
            log(f"  ONNX export failed ({errors[-1]})")
    raise RuntimeError("; ".join(errors))


def conv_flops(model: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> int:
    """FLOPs (2 per multiply-add) of one forward pass through every `Conv2d`, `ConvTranspose2d`
    and `Linear` of `model` on `inputs`: the GEMM-shaped work, which is nearly all of LR-ASPP.
    PWC-Net's cost volume, warps and resizes are not counted (a few percent of its work)."""
    total = 0

    def hook(module: torch.nn.Module, args: tuple, out: torch.Tensor) -> None:
        nonlocal total
        if isinstance(module, torch.nn.Conv2d):
            per_output = module.in_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
            total += 2 * out.numel() * per_output
        elif isinstance(module, torch.nn.ConvTranspose2d):
            x = args[0]
            per_input = module.out_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
            total += 2 * x.numel() * per_input
        elif isinstance(module, torch.nn.Linear):
            total += 2 * out.numel() * module.in_features

    kinds = (torch.nn.Conv2d, torch.nn.ConvTranspose2d, torch.nn.Linear)
    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, kinds)]
    try:
        with torch.no_grad():
            model(*inputs)
    finally:
        for h in handles:
            h.remove()
    return total
