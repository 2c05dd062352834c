"""Training checkpoint → the daemon's safetensors files.

    python -m semshare_train.export RUN_DIR_OR_CKPT --seg-out seg.safetensors [--dual-out dual.safetensors]
    python -m semshare_train.export RUN --seg-out seg.safetensors --check-image IMG.png --semshared PATH

- `--seg-out`: the plain segmentation network, laid out exactly like
  `service/tests/fixtures/lraspp/weights.safetensors` (torchvision `lraspp_mobilenet_v3_large`
  state-dict names, f16 floats, i64 `num_batches_tracked`, the same metadata), which
  `semshared infer --weights` and `semshared serve --weights` load.
- `--dual-out` (an `ffm` or `finetune` run): the dual model (`service/src/model/dual.rs`),
  metadata `semshare.classes`, `semshare.ffm60`, `semshare.ffm120` and, loosely coupled, prefixes
  `seg.`, `ffm60.`, `ffm120.`, `semshare.mode = loosely`, `semshare.flow = none`; loosely coupled
  with a PWC-Net (`ffm --flow-run`), also `flow.`, `semshare.flow = pwc` and
  `semshare.flow_scale` (`--flow-scale`, default the run's); tightly coupled (an `--init` chain
  from a `tight` run), also `light.` and `flow.`, `semshare.mode = tightly`, `semshare.flow = tight`.
- `--flow-out` (a `flow` run): the PWC-Net with NVlabs names, f16, as `semshared infer --model
  pwcnet --weights` loads it (the configuration is read from the shapes); `--check-pair A B`
  compares `semshared infer --model pwcnet` with PyTorch's `ptlflow_pipeline` on two PNGs.
- `--check-image`: runs `semshared infer` on the exported seg file and compares its labels with
  PyTorch's on the same image (the f16-rounded weights, f32 compute).
- `--check-dual CAM120 CAM60` (with `--dual-out`): the same for the dual model on a pair
  (`semshared infer --model dual` against `dual.DualLoosely` / `dual.DualTightly`), both cameras.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from . import data, dual, flow_train
from .ffm import build_ffm, ffm_mid
from .fixtures import NUM_CLASSES, build_model, load_weights, read_rgb, to_input
from .train import load_init, split_prefix

SEG_METADATA = {"format": "pt", "arch": "torchvision lraspp_mobilenet_v3_large", "num_classes": str(NUM_CLASSES)}


def f16_state(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in sd.items():
        v = v.detach().cpu()
        if v.is_floating_point():
            h = v.half()
            if not torch.isfinite(h).all():
                raise ValueError(f"{k}: does not fit float16 (|max| {v.abs().max():.3g})")
            v = h
        out[k] = v.contiguous()
    return out


def export(ckpt: Path, seg_out: Path | None, dual_out: Path | None, flow_out: Path | None = None,
           flow_scale: float | None = None) -> dict:
    sd, cfg = load_init(ckpt)
    if cfg["stage"] == "flow":
        if seg_out or dual_out or not flow_out:
            raise SystemExit("a flow run exports --flow-out only")
        flow_train.build_pwc(cfg["pwc"]).load_state_dict(sd, strict=True)
        save_file(f16_state(sd), str(flow_out), metadata={"format": "pt", "arch": f"pwcnet {cfg['pwc']}"})
        print(f"wrote {flow_out} ({len(sd)} tensors, PWC-Net {cfg['pwc']})")
        return cfg
    if flow_out:
        raise SystemExit("--flow-out needs a flow run")
    if cfg["stage"] in ("seg", "tight") and dual_out:
        raise SystemExit(f"--dual-out needs an ffm or finetune run (a {cfg['stage']} run has no fusion modules)")
    if cfg["stage"] == "seg":
        seg_sd = sd
    else:
        seg_sd = split_prefix(sd, "seg.")
    build_model().load_state_dict(seg_sd, strict=True)  # every key present and shaped as torchvision's
    if seg_out:
        save_file(f16_state(seg_sd), str(seg_out), metadata=SEG_METADATA)
        print(f"wrote {seg_out} ({len(seg_sd)} tensors)")
    if dual_out:
        tightly = cfg.get("mode") == "tightly"
        pwc = not tightly and cfg.get("flow_pwc") is not None
        prefixes = ("seg.", "ffm60.", "ffm120.") + (("light.", "flow.") if tightly else ("flow.",) if pwc else ())
        unknown = [k for k in sd if not k.startswith(prefixes)]
        if unknown:
            raise SystemExit(f"unexpected keys in the checkpoint: {unknown[:5]}")
        metadata = {
            "semshare.mode": "tightly" if tightly else "loosely",
            "semshare.flow": "tight" if tightly else "pwc" if pwc else "none",
            "semshare.classes": str(NUM_CLASSES),
            "semshare.ffm60": cfg["ffm60"],
            "semshare.ffm120": cfg["ffm120"],
        }
        if pwc:
            scale = flow_scale if flow_scale is not None else cfg["flow_scale"]
            if not 0 < scale <= 1:
                raise SystemExit(f"--flow-scale {scale}: must be in (0, 1]")
            metadata["semshare.flow_scale"] = repr(float(scale))
        elif flow_scale is not None:
            raise SystemExit("--flow-scale is for a loosely coupled model with a PWC-Net")
        runs_with = "model" if tightly or pwc else "none"  # the correspondence the daemon computes for this file
        if cfg.get("flow", "none") != runs_with:
            raise SystemExit(f"trained with --flow {cfg['flow']}, but the daemon runs a {metadata['semshare.mode']} "
                             f"file with --flow {runs_with}'s correspondence (the exact gt flow does not exist at "
                             f"run time): export a --flow {runs_with} run")
        save_file(f16_state(sd), str(dual_out), metadata=metadata)
        print(f"wrote {dual_out} ({len(sd)} tensors, {metadata})")
    return cfg


@torch.no_grad()
def check_against_semshared(seg_file: Path, image: Path, semshared: str, threads: int) -> float:
    """Share of pixels where `semshared infer`'s labels equal PyTorch's on the exported file."""
    torch.set_num_threads(threads)
    model = load_weights(seg_file).eval()
    rgb = read_rgb(image)
    ours = model(to_input(rgb, torch.float32))["out"][0]
    labels_pt = ours.argmax(0).numpy().astype(np.uint8)
    top2 = ours.topk(2, dim=0).values
    margin = (top2[0] - top2[1]).numpy()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "labels.png"
        subprocess.run([semshared, "infer", "--weights", str(seg_file), "--image", str(image),
                        "--labels-out", str(out), "--threads", str(threads)], check=True)
        labels_rs = data.read_png(out)
    assert labels_rs.shape == labels_pt.shape, (labels_rs.shape, labels_pt.shape)
    agree = labels_rs == labels_pt
    share = float(agree.mean())
    near_tie = margin < 1e-3
    print(f"{image.name}: semshared vs PyTorch labels agree on {share:.4%} of {agree.size} pixels; "
          f"{int((~agree).sum())} differ, {int((~agree & near_tie).sum())} of them within 1e-3 of a tie; "
          f"PyTorch class histogram {np.bincount(labels_pt.ravel(), minlength=NUM_CLASSES).tolist()}")
    return share


@torch.no_grad()
def check_flow_against_semshared(flow_file: Path, pwc: str, a: Path, b: Path, semshared: str, threads: int) -> float:
    """Mean end-point difference (px) between `semshared infer --model pwcnet` and PyTorch."""
    torch.set_num_threads(threads)
    model = flow_train.build_pwc(pwc)
    model.load_state_dict({k: v.float() for k, v in load_file(str(flow_file)).items()}, strict=True)
    model.eval()
    img1 = torch.from_numpy(read_rgb(a)).permute(2, 0, 1)[None].float() / 255
    img2 = torch.from_numpy(read_rgb(b)).permute(2, 0, 1)[None].float() / 255
    ours = flow_train.full_flow(model, img1, img2)[0].permute(1, 2, 0).numpy()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "flow.flo"
        subprocess.run([semshared, "infer", "--model", "pwcnet", "--weights", str(flow_file), "--pair", str(a), str(b),
                        "--flow-out", str(out), "--threads", str(threads)], check=True)
        theirs = data.read_flo(out)
    diff = np.linalg.norm(ours - theirs, axis=2)
    print(f"{a.name} → {b.name}: semshared vs PyTorch flow: mean |Δ| {diff.mean():.2e} px, max {diff.max():.2e} px; "
          f"mean |flow| {np.linalg.norm(ours, axis=2).mean():.3f} px")
    return float(diff.mean())


def load_dual(path: Path) -> nn.Module:
    """An exported dual file as its PyTorch reference (`dual.DualLoosely` / `dual.DualTightly`,
    wrapped in `dual.WithLogitBias` if the file carries logit offsets)."""
    from safetensors import safe_open
    meta = safe_open(str(path), "pt").metadata()
    sd = {k: v.float() if v.is_floating_point() else v for k, v in load_file(str(path)).items()}
    kind60, kind120 = meta["semshare.ffm60"], meta["semshare.ffm120"]
    ffm60 = build_ffm(kind60, 40, NUM_CLASSES, ffm_mid(kind60, sd, "ffm60."))
    ffm120 = build_ffm(kind120, NUM_CLASSES, NUM_CLASSES, ffm_mid(kind120, sd, "ffm120."))
    if meta["semshare.mode"] == "tightly":
        model = dual.DualTightly(build_model(), dual.LightPyramid(), dual.TightFlow(), ffm60, ffm120)
    else:
        pwc = pwc_of(split_prefix(sd, "flow.")) if meta["semshare.flow"] == "pwc" else None
        model = dual.DualLoosely(build_model(), ffm60, ffm120, flow=pwc,
                                 flow_scale=float(meta.get("semshare.flow_scale", dual.FLOW_SCALE)))
    bias = {name: sd.pop(name) for name in dual.LOGIT_BIAS if name in sd}
    model.load_state_dict(sd, strict=True)
    return (dual.WithLogitBias(model, bias) if bias else model).eval()


def pwc_of(sd: dict[str, torch.Tensor]) -> nn.Module:
    """The PWC-Net configuration (lite or NVlabs) whose state dict `sd` is, built."""
    name = flow_train.pwc_config_of(sd)
    if name is None:
        raise SystemExit("flow.: neither a lite nor an NVlabs PWC-Net state dict")
    return flow_train.build_pwc(name)


@torch.no_grad()
def check_dual_against_semshared(dual_file: Path, cam120: Path, cam60: Path, semshared: str, threads: int) -> float:
    """Share of pixels (both cameras) where `semshared infer --model dual` labels like PyTorch."""
    torch.set_num_threads(threads)
    model = load_dual(dual_file)
    rgb120, rgb60 = read_rgb(cam120), read_rgb(cam60)
    h = data.SimExport(cam120.parent).homography((rgb120.shape[1], rgb120.shape[0]), (rgb60.shape[1], rgb60.shape[0]))
    def img(rgb: np.ndarray) -> torch.Tensor:  # RGB in [0, 1], NCHW: what the references take
        return torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255

    out = model(img(rgb120), img(rgb60), h)
    agree, total = 0, 0
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([semshared, "infer", "--model", "dual", "--weights", str(dual_file), "--pair", str(cam120),
                        str(cam60), "--labels-out", tmp, "--threads", str(threads)], check=True, capture_output=True)
        for cam, key, rgb in (("120", "logits120", rgb120), ("60", "logits60", rgb60)):
            labels_pt, margin = dual.labels_and_margin(out[key], rgb.shape[0], rgb.shape[1])
            labels_rs = data.read_png(Path(tmp) / f"labels{cam}.png")
            same = labels_rs == labels_pt.numpy()
            near_tie = margin.numpy() < 1e-3
            print(f"CAM-{cam} {rgb.shape[1]}×{rgb.shape[0]}: semshared vs PyTorch labels agree on {same.mean():.4%}; "
                  f"{int((~same).sum())} differ, {int((~same & near_tie).sum())} of them within 1e-3 of a tie")
            agree, total = agree + int(same.sum()), total + same.size
    return agree / total


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt", type=Path, help="a run directory (its last.pt) or a checkpoint file")
    p.add_argument("--seg-out", type=Path)
    p.add_argument("--dual-out", type=Path)
    p.add_argument("--flow-out", type=Path)
    p.add_argument("--flow-scale", type=float,
                   help="--dual-out with a PWC-Net: semshare.flow_scale (default: the run's --flow-scale); e.g. the "
                        "run's scale × training size / the daemon's size keeps the network at its training resolution")
    p.add_argument("--check-pair", type=Path, nargs=2, metavar=("A", "B"),
                   help="compare semshared infer --model pwcnet with PyTorch on two PNGs (with --flow-out)")
    p.add_argument("--check-dual", type=Path, nargs=2, metavar=("CAM120", "CAM60"),
                   help="compare semshared infer --model dual with PyTorch on a pair of an export (with --dual-out)")
    p.add_argument("--check-image", type=Path, action="append", default=[],
                   help="compare semshared infer with PyTorch on this PNG (repeatable)")
    p.add_argument("--semshared", default="semshared", help="the semshared binary")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if not (args.seg_out or args.dual_out or args.flow_out):
        p.error("nothing to do: give --seg-out, --dual-out or --flow-out")
    seg_out = args.seg_out
    with tempfile.TemporaryDirectory() as tmp:
        if args.check_image and not seg_out:
            seg_out = Path(tmp) / "seg.safetensors"
        cfg = export(args.ckpt, seg_out, args.dual_out, args.flow_out, args.flow_scale)
        if args.check_dual:
            if not args.dual_out:
                p.error("--check-dual needs --dual-out")
            check_dual_against_semshared(args.dual_out, *args.check_dual, args.semshared, args.threads)
        if args.check_pair:
            check_flow_against_semshared(args.flow_out, cfg["pwc"], *args.check_pair, args.semshared, args.threads)
        for image in args.check_image:
            check_against_semshared(seg_out, image, args.semshared, args.threads)


if __name__ == "__main__":
    main()
