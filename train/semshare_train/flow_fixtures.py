"""Golden fixtures for the Rust PWC-Net (`service/tests/models/pwcnet_parity.rs`, `tests/models/infer_cli.rs`).

Regenerate (from the repository root, with train/requirements-flow.txt installed):

    cd train && python -m semshare_train.flow_fixtures --out ../service/tests/fixtures/pwcnet

The outside reference is ptlflow 0.4.2's `pwcnet` (`ptlflow.get_model("pwcnet")`): its random
weights, rounded to f16, are written with ptlflow's own key names; the expected flow is what that
ptlflow model returns for `{"images": [A, B]}` (RGB in [0, 1]). `semshare_train.pwcnet` is asserted
to reproduce it on the same weights, and its lite configuration gives the lite fixtures.
Deterministic: fixed seeds, one CPU thread.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file
from torch import Tensor, nn

from .pwcnet import PwcConfig, PwcNet, cost_volume, ptlflow_pipeline, warp

SEED = 20251215
HEIGHT, WIDTH = 97, 151  # not multiples of 64: ptlflow resizes to 128×192 and back
SHIFT = (3, -2)  # image B is image A moved by (dx, dy) pixels, plus noise
LITE = PwcConfig(
    dense=False,
    context=False,
    finest_level=2,
    pyramid_channels=(8, 8, 16, 16, 24, 24),
    decoder_channels=(32, 32, 24, 16, 8),
)
# ptlflow samples the cost volume with grid_sample at not-quite-integer coordinates; ours shifts
# exactly, so the two differ by float noise (px at input resolution).
PTLFLOW_TOLERANCE = 1e-3


def set_determinism() -> None:
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(SEED)


def textured_pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Blurred colour noise + blobs, uint8 HxWx3; B is A shifted by SHIFT with fresh noise."""
    pad = 8
    h, w = HEIGHT + 2 * pad, WIDTH + 2 * pad
    base = rng.uniform(0, 1, size=(3, h, w)).astype(np.float32)
    t = torch.from_numpy(base)[None]
    t = F.avg_pool2d(F.pad(t, (2, 2, 2, 2), mode="reflect"), 5, 1)  # 2-pixel texture scale
    yy, xx = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    blobs = np.zeros((3, h, w), np.float32)
    for _ in range(5):
        cy, cx, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.05, 0.2)
        blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r))
        blobs += (blob[None] * rng.uniform(-0.6, 0.6, size=(3, 1, 1))).astype(np.float32)
    img = t[0].numpy() + blobs
    img = (img - img.min()) / (img.max() - img.min()) * 255.0
    dx, dy = SHIFT
    a = img[:, pad : pad + HEIGHT, pad : pad + WIDTH]
    b = img[:, pad - dy : pad - dy + HEIGHT, pad - dx : pad - dx + WIDTH]
    a = a + rng.normal(0, 2.0, size=a.shape)
    b = b + rng.normal(0, 2.0, size=b.shape)
    to_u8 = lambda x: np.clip(np.rint(x), 0, 255).astype(np.uint8).transpose(1, 2, 0).copy()
    return to_u8(a), to_u8(b)


def to_input(rgb: np.ndarray) -> Tensor:
    """uint8 HxWx3 → float (1, 3, H, W) RGB in [0, 1]."""
    return torch.from_numpy(rgb).permute(2, 0, 1).float().div(255.0)[None]


def randomise(model: nn.Module, gen: torch.Generator) -> None:
    """Kaiming-normal weights (as ptlflow's init) and small random biases, the flow predictors
    scaled by 0.1 so flows stay a few pixels (unscaled, random decoders predict up to ~90 px on
    a 97×151 image and amplify float noise accordingly), then rounded to f16 so the f16 file
    and the f32 models hold the same values."""
    with torch.no_grad():
        for name, m in model.named_modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                fan_in = m.weight[0].numel() if isinstance(m, nn.Conv2d) else m.weight.shape[0] * 16
                std = (2.0 / fan_in) ** 0.5
                if name.startswith(("predict_flow", "dc_conv7")):
                    std *= 0.1
                m.weight.copy_(torch.randn(m.weight.shape, generator=gen) * std)
                m.bias.copy_(torch.randn(m.bias.shape, generator=gen) * 0.05)
        for p in model.parameters():
            p.copy_(p.half().float())


def f16_state(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().half().contiguous() for k, v in model.state_dict().items()}


def nchw(t: Tensor) -> Tensor:
    return t.detach().float().contiguous()


def write_png(rgb: np.ndarray, path: Path) -> None:
    Image.fromarray(rgb, mode="RGB").save(path, format="PNG", optimize=True)


def kernel_cases(gen: torch.Generator) -> dict[str, Tensor]:
    """Small cost-volume and warp cases, to pin the kernels to PyTorch's arithmetic."""
    f1 = torch.randn(1, 7, 9, 13, generator=gen)
    f2 = torch.randn(1, 7, 9, 13, generator=gen)
    x = torch.randn(1, 5, 11, 14, generator=gen)
    flow = torch.randn(1, 2, 11, 14, generator=gen) * 3.0
    flow[0, 0, 0, :4] = torch.tensor([-1.0, 13.0, 0.00005, -0.00005])  # on and near the border
    return {
        "corr_f1": f1,
        "corr_f2": f2,
        "corr_expected": cost_volume(f1, f2),
        "warp_input": x,
        "warp_flow": flow,
        "warp_expected": warp(x, flow),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    set_determinism()
    import ptlflow  # imported late: it is slow and noisy

    rng = np.random.default_rng(SEED)
    gen = torch.Generator().manual_seed(SEED)
    a, b = textured_pair(rng)
    write_png(a, out / "frame_a.png")
    write_png(b, out / "frame_b.png")
    img1, img2 = to_input(a), to_input(b)

    # --- ptlflow pwcnet (NVlabs PWC-Net-DC) -------------------------------------------------
    reference = ptlflow.get_model("pwcnet").eval()
    randomise(reference, gen)
    state = f16_state(reference)
    save_file(state, str(out / "pwcnet_ptlflow.safetensors"))
    with torch.no_grad():
        flow_ptlflow = reference({"images": torch.stack([img1, img2], 1)})["flows"][:, 0]

    ours = PwcNet(PwcConfig.nvlabs()).eval()
    ours.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
    taps: dict[str, Tensor] = {}
    with torch.no_grad():
        flow_ours = ptlflow_pipeline(ours, img1, img2)
        th, tw = 128, 192
        prep = lambda im: F.interpolate(torch.flip(im, [-3]), size=(th, tw), mode="bilinear", align_corners=True)
        net_in1, net_in2 = prep(img1), prep(img2)
        net_flow = ours(net_in1, net_in2, taps)
    diff = (flow_ours - flow_ptlflow).abs().max().item()
    assert diff <= PTLFLOW_TOLERANCE, f"semshare_train.pwcnet differs from ptlflow by {diff} px"
    print(f"nvlabs: |flow| max {flow_ptlflow.abs().max():.3f} px, ours vs ptlflow {diff:.2e} px")
    save_file(
        {
            "flow": nchw(flow_ptlflow),
            "net_input1": nchw(net_in1),
            "net_input2": nchw(net_in2),
            "net_flow": nchw(net_flow),
            **{k: nchw(v) for k, v in taps.items() if k in ("corr6", "flow6", "flow4", "c1_2", "corr2")},
        },
        str(out / "pwcnet_expected.safetensors"),
    )

    # --- lite ------------------------------------------------------------------------------
    lite = PwcNet(LITE).eval()
    randomise(lite, gen)
    save_file(f16_state(lite), str(out / "lite_weights.safetensors"))
    lite_taps: dict[str, Tensor] = {}
    with torch.no_grad():
        lite_flow = ptlflow_pipeline(lite, img1, img2)
        lite_net = lite(net_in1, net_in2, lite_taps)
    print(f"lite: |flow| max {lite_flow.abs().max():.3f} px")
    save_file(
        {"flow": nchw(lite_flow), "net_flow": nchw(lite_net), "flow6": nchw(lite_taps["flow6"])},
        str(out / "lite_expected.safetensors"),
    )

    save_file({k: v.contiguous() for k, v in kernel_cases(gen).items()}, str(out / "kernels.safetensors"))


if __name__ == "__main__":
    main()
