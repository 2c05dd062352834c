"""The paper's multi-stage training schedule (section IV.B) on a `semshare sim export`.

    python -m semshare_train.train STAGE --data DIR --run RUN_DIR [options]

Stages (each one run directory; a later stage takes the previous one's run with `--init`):
- `seg`:      LR-ASPP MobileNetV3-large on the images of both cameras; cross-entropy, SGD
              (momentum 0.9), poly learning rate (power 0.9).
- `ffm`:      the loosely coupled dual model's fusion modules with the segmentation network (and
              the flow) frozen: first FFM-60 (CAM-60 loss) for half the steps, then FFM-120
              (CAM-120 loss) with FFM-60 frozen too, each with its own poly schedule (the paper
              trains them one after the other "in the same way").
- `finetune`: the whole dual model (segmentation network and both FFMs) with the flow frozen.
- `flow`:     PWC-Net (lite) for the sharing module: supervised multi-scale EPE on the sim pairs'
              exact flow and on Data_Sim, then the unsupervised and the semantic loss
              (`--flow-loss`, see `semshare_train.flow_train`); Adam, step schedule.
- `tight`:    the tightly coupled model's CAM-60 light pyramid and flow decoders (`dual.LightPyramid`,
              `dual.TightFlow`) on the frozen segmentation network's CAM-120 features (`--init`: a
              seg run): the multi-scale EPE of `flow` on the sim pairs' exact flow, Adam, step
              schedule (the paper: "only one of the feature extraction parts and the optical flow
              estimation part were needed to be trained", same settings as the loosely PWC-Net).
              Its run is the `--init` of a tightly coupled `ffm` stage.

The sharing module's correspondence is `--flow none` (stage I only: the homography, which is what
the daemon's `semshare.flow = none` models run), `--flow gt` (the export's exact flow: the upper
bound that a flow network approaches) or `--flow model` (the model's own flow network, frozen: the
tightly coupled decoders of an `--init` chain that starts with a `tight` run, or the PWC-Net that
`ffm --flow-run FLOW_RUN` puts into the loosely coupled model; the default, and what the daemon
runs, for a model with a flow network).

Running the same command again resumes from RUN_DIR/last.pt (model, optimiser, step, data
order), so a run survives being stopped at any moment: it checkpoints every `--ckpt-every` steps,
at the end of each epoch, and on SIGINT / SIGTERM (then exits with 130 / 143).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn, Tensor
from torch.utils.data import DataLoader, Subset

from . import data, dual, flow_train, sharing
from .ffm import FFM_TYPES, build_ffm, ffm_mid
from .fixtures import build_model

NUM_CLASSES = len(data.CLASSES)
LIGHT_CHANNELS = 40
STAGE_DEFAULTS = {  # paper: seg lr 0.015 (batch 16), FFM lr 0.001 (batch 4), fine-tune as seg
    "seg": {"lr": 0.015, "batch": 8, "epochs": 20},
    "ffm": {"lr": 0.001, "batch": 4, "epochs": 4},
    "finetune": {"lr": 0.015, "batch": 4, "epochs": 4},
    "flow": {"lr": 0.0005, "batch": 4, "epochs": 10},  # paper: 0.0005, batch 8
    "tight": {"lr": 0.0005, "batch": 4, "epochs": 10},  # paper: as the loosely PWC-Net
}
ADAM_STAGES = ("flow", "tight")  # Adam, the learning rate halved at 1/3, 2/3, 5/6
FLOW_ONLY = ("pwc", "flow_loss", "flow_data")
SEG_ONLY = ("scales", "rare_crop", "init_weights")  # the crop itself (--crop) is seg's or flow's
RESUMABLE_CHANGES = ("bn_recal", "val_limit", "val_every", "ckpt_every")  # options a resumed run may change
COMPAT_DEFAULTS = {  # what configs written before `tight`, `--flow-run` and the crops meant
    ("ffm", "mode"): "loosely", ("finetune", "mode"): "loosely",
    ("ffm", "flow_scale"): 0.4, ("finetune", "flow_scale"): 0.4,
    **{(stage, "class_weights"): "none" for stage in ("seg", "ffm", "finetune")},
    **{(stage, "ohem"): 0.0 for stage in ("seg", "ffm", "finetune")},
    ("finetune", "loss60_weight"): 1.0,
    **{(stage, "rare_crop"): 0.0 for stage in STAGE_DEFAULTS},
    **{(stage, "amp"): False for stage in STAGE_DEFAULTS},
}
OHEM_MIN_KEPT = 4096  # OHEM keeps at least this many pixels of a batch (all of them if fewer)
PROBE_STEPS = 12  # --minutes: the steps timed (after the first two) to size the run


# --------------------------------------------------------------------------- metrics


def confusion(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """NUM_CLASSES² confusion matrix (rows: target, columns: prediction), ignoring 255."""
    keep = target != data.IGNORE_INDEX
    if mask is not None:
        keep &= mask
    idx = target[keep].long() * NUM_CLASSES + pred[keep].long()
    return torch.bincount(idx.cpu(), minlength=NUM_CLASSES**2).view(NUM_CLASSES, NUM_CLASSES)


def iou_report(conf: Tensor) -> dict[str, object]:
    """Per-class IoU (NaN for a class absent from both prediction and target), mIoU over the
    present classes, pixel accuracy."""
    conf = conf.double()
    tp = conf.diag()
    union = conf.sum(0) + conf.sum(1) - tp
    iou = torch.where(union > 0, tp / union.clamp(min=1), torch.full_like(tp, float("nan")))
    present = ~torch.isnan(iou)
    return {
        "iou": {name: (None if math.isnan(v) else round(v * 100, 2)) for name, v in zip(data.CLASSES, iou.tolist())},
        "miou": round(float(iou[present].mean()) * 100, 2) if present.any() else None,
        "pixel_acc": round(float(tp.sum() / conf.sum().clamp(min=1)) * 100, 2),
    }


def format_report(name: str, rep: dict[str, object]) -> str:
    ious = " ".join(f"{k}={'-' if v is None else f'{v:.1f}'}" for k, v in rep["iou"].items())
    return f"{name}: mIoU {rep['miou']} acc {rep['pixel_acc']} | {ious}"


# --------------------------------------------------------------------------- dual model, batched


class SharingMaps:
    """The sharing module's maps for a batch, as `grid_sample` grids (cached when they do not
    depend on the sample: `--flow none`, or no flow passed)."""

    def __init__(self, flow_mode: str) -> None:
        self.flow_mode = flow_mode
        self.cache: dict[tuple, tuple[Tensor, Tensor]] = {}

    def grid(self, kind: str, h: np.ndarray, size120, size60, flow: Tensor | None, grid_src, grid_dst,
             device) -> tuple[Tensor, Tensor]:
        """(normalised grid (1, h, w, 2), valid (1, 1, h, w)) for one sample."""
        key = (kind, size120, size60, grid_src, grid_dst, h.tobytes())
        if flow is None and key in self.cache:
            return self.cache[key]
        fn = sharing.map_60_to_120 if kind == "60" else sharing.map_120_to_60
        coords, valid = fn(h, size120, size60, flow, grid_src, grid_dst)
        src_h, src_w = grid_dst
        gx = (coords[..., 0] + 0.5) / src_w * 2 - 1
        gy = (coords[..., 1] + 0.5) / src_h * 2 - 1
        out = (torch.stack([gx, gy], -1)[None].float().to(device), valid[None, None].float().to(device))
        if flow is None:
            self.cache[key] = out
        return out

    def batch(self, kind: str, hs: Tensor, size120, size60, flows: Tensor | None, grid_src, grid_dst,
              device) -> tuple[Tensor, Tensor]:
        grids, valids = [], []
        for i in range(hs.shape[0]):
            flow = flows[i:i + 1].detach().cpu() if (flows is not None and self.flow_mode != "none") else None
            g, v = self.grid(kind, hs[i].cpu().numpy(), size120, size60, flow, grid_src, grid_dst, device)
            grids.append(g)
            valids.append(v)
        return torch.cat(grids), torch.cat(valids)


def warp(src: Tensor, grid: Tensor, valid: Tensor) -> Tensor:
    """`sharing.warp_features` for a batch: bilinear, border padding, zero where invalid."""
    out = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out * valid


def tight_forward(model: dual.DualTightly, maps: SharingMaps, batch: dict[str, Tensor], frozen_seg: bool,
                  frozen_flow: bool) -> dict[str, Tensor]:
    """The tightly coupled model up to the sharing module, for a batch: CAM-120's logits, CAM-60's
    light pyramid, and the flow (`flow`: on CAM-60's 1/4 grid, in that grid's pixels, as
    `DualTightly.forward`; `flow_levels`: each decoder level's flow / 20 in full-resolution pixels)."""
    x120, x60 = batch["img120"], batch["img60"]
    size120 = (x120.shape[3], x120.shape[2])
    size60 = (x60.shape[3], x60.shape[2])
    with torch.set_grad_enabled(not frozen_seg and torch.is_grad_enabled()):
        feats120, logits120 = dual.seg_features(model.seg, x120)
    with torch.set_grad_enabled(not frozen_flow and torch.is_grad_enabled()):
        p60 = model.light(x60)
        w120 = {}
        for level, f in feats120.items():
            g, v = maps.batch("60", batch["h"], size120, size60, None, tuple(p60[level - 1].shape[2:]),
                              tuple(f.shape[2:]), x120.device)
            w120[level] = warp(f, g, v)
        levels: dict[int, Tensor] = {}
        finest = model.flow(p60, w120, levels)
    return {"logits120": logits120, "light60": p60[dual.TIGHT_FINEST], "flow_levels": levels,
            "flow": finest * (dual.DIV_FLOW / 2**dual.TIGHT_FINEST)}


def dual_forward(model: dual.DualLoosely | dual.DualTightly, maps: SharingMaps, batch: dict[str, Tensor],
                 frozen_seg: bool, detach60: bool) -> dict[str, Tensor]:
    """`DualLoosely.forward` / `DualTightly.forward` for a batch (the same computation, maps per
    sample); the flow network, if any, is frozen. The correspondence is `maps.flow_mode`'s."""
    x120, x60 = batch["img120"], batch["img60"]
    size120 = (x120.shape[3], x120.shape[2])
    size60 = (x60.shape[3], x60.shape[2])
    model_flow = None
    if isinstance(model, dual.DualTightly):
        front = tight_forward(model, maps, batch, frozen_seg, frozen_flow=True)
        logits120, light60, model_flow = front["logits120"], front["light60"], front["flow"]
    else:
        with torch.set_grad_enabled(not frozen_seg and torch.is_grad_enabled()):
            logits120 = model.seg.classifier(model.seg.backbone(x120))
            light60 = model.light(x60)
        if model.flow is not None and maps.flow_mode == "model":
            with torch.no_grad():  # the reference's stage I and PWC-Net, per sample, on RGB in [0, 1]
                model_flow = torch.cat([
                    model.estimate_flow(data.denormalise(x120[i])[None], data.denormalise(x60[i])[None],
                                        batch["h"][i].cpu().numpy()) for i in range(x120.shape[0])])
    grid120, grid60 = tuple(logits120.shape[2:]), tuple(light60.shape[2:])
    flows = model_flow if maps.flow_mode == "model" else batch.get("flow")
    g60, v60 = maps.batch("60", batch["h"], size120, size60, flows, grid60, grid120, x120.device)
    logits60 = model.ffm60(light60, warp(logits120, g60, v60))
    g120, v120 = maps.batch("120", batch["h"], size120, size60, flows, grid120, grid60, x120.device)
    shared120 = warp(logits60.detach() if detach60 else logits60, g120, v120)
    fused = model.ffm120(logits120, shared120)
    out120 = torch.where(v120 > 0, fused, logits120)
    out = {"logits120": out120, "logits60": logits60, "seg_logits120": logits120, "overlap120": v120}
    if flows is not None:
        out["flow"] = flows
    return out


def up(logits: Tensor, like: Tensor) -> Tensor:
    return F.interpolate(logits, size=like.shape[-2:], mode="bilinear", align_corners=False)


def overlap_full(maps: SharingMaps, batch: dict[str, Tensor], flows: Tensor | None) -> Tensor:
    """CAM-120's overlap region at full resolution (B, H, W) bool, as the daemon's map defines it
    (`flows`: the correspondence the forward pass used)."""
    x120, x60 = batch["img120"], batch["img60"]
    size120 = (x120.shape[3], x120.shape[2])
    size60 = (x60.shape[3], x60.shape[2])
    _, v = maps.batch("120", batch["h"], size120, size60, flows, tuple(x120.shape[2:]),
                      tuple(x60.shape[2:]), x120.device)
    return v[:, 0] > 0


# --------------------------------------------------------------------------- run directory


class Stop:
    """SIGINT / SIGTERM set a flag; the loop checkpoints after the current step and exits."""

    def __init__(self) -> None:
        self.signum: int | None = None
        signal.signal(signal.SIGINT, self.handler)
        signal.signal(signal.SIGTERM, self.handler)

    def handler(self, signum, _frame) -> None:
        if self.signum is not None:  # a second signal: exit at once
            sys.exit(128 + signum)
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: checkpointing after this step", flush=True)


def save_checkpoint(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def log_json(run: Path, record: dict) -> None:
    with open(run / "log.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


def load_init(path: Path) -> tuple[dict[str, Tensor], dict]:
    """A run directory (its last.pt), a checkpoint file, or an exported dual file (`export
    --dual-out`, e.g. a shipped model) → (model state dict, its config)."""
    if path.suffix == ".safetensors":
        return dual_file_init(path)
    if path.is_dir():
        path = path / "last.pt"
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt.get("reason") != "epoch" or ckpt["step"] < ckpt["config"]["steps"]:
        print(f"note: {path} is step {ckpt['step']}/{ckpt['config']['steps']} ({ckpt.get('reason')}), "
              "not a finished run; RUN/epoch.pt is the last validated state", flush=True)
    return ckpt["model"], ckpt["config"]


def read_safetensors(path: Path, flag: str) -> tuple[dict[str, str], dict[str, Tensor]]:
    """(metadata, tensors with the floating-point ones in f32) of a safetensors file; an error
    naming `flag` and the file if it is missing or not safetensors."""
    from safetensors import safe_open
    from safetensors.torch import load_file
    try:
        meta = safe_open(str(path), "pt").metadata() or {}
        sd = load_file(str(path))
    except Exception as err:  # a missing file, or not safetensors
        raise SystemExit(f"{flag} {path}: {err}")
    return meta, {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}


def split_prefix(sd: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    """The tensors whose names start with `prefix`, the prefix removed."""
    return {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}


def dual_file_init(path: Path) -> tuple[dict[str, Tensor], dict]:
    """An exported dual file as the finished ffm stage it was exported from: its tensors in f32
    (the file's f16 values) and the config fields that the ffm and finetune stages check, so that
    a shipped model can be fine-tuned, or its FFMs retrained, without the run that made it."""
    meta, sd = read_safetensors(path, "--init")
    offsets = [name for name in dual.LOGIT_BIAS if sd.pop(name, None) is not None]
    if offsets:
        print(f"note: --init {path}: its logit offsets {offsets} (fitted after training by calibrate.py) are "
              "dropped; fit them again on the new run's export", flush=True)
    mode, flow = meta.get("semshare.mode"), meta.get("semshare.flow")
    if mode not in ("loosely", "tightly"):
        raise SystemExit(f"--init {path}: not an exported dual file (semshare.mode = {mode!r}); a segmentation "
                         "network's file starts the seg stage (--init-weights)")
    kinds = (meta.get("semshare.ffm60"), meta.get("semshare.ffm120"))
    try:
        mids = {ffm_mid(kind, sd, prefix) for kind, prefix in zip(kinds, ("ffm60.", "ffm120."))} - {0}
    except ValueError as err:
        raise SystemExit(f"--init {path}: {err}")
    if len(mids) > 1:
        raise SystemExit(f"--init {path}: its FFMs have different hidden widths {sorted(mids)} (one --ffm-mid)")
    cfg = {"stage": "ffm", "mode": mode, "ffm60": kinds[0], "ffm120": kinds[1],
           "ffm_mid": mids.pop() if mids else 32, "flow": "model" if flow in ("tight", "pwc") else "none",
           "flow_pwc": None, "steps": 0, "init_file": str(path)}
    if flow == "pwc":
        cfg["flow_pwc"] = flow_train.pwc_config_of(split_prefix(sd, "flow."))
        if cfg["flow_pwc"] is None:
            raise SystemExit(f"--init {path}: its flow. tensors are neither PWC-Net configuration (lite, nvlabs)")
        cfg["flow_scale"] = float(meta.get("semshare.flow_scale", dual.FLOW_SCALE))
    return sd, cfg


class Progress:
    """One updating line on a terminal; a line every `every` steps otherwise (e.g. under nohup)."""

    def __init__(self, total: int, every: int) -> None:
        self.total = total
        self.every = every
        self.tty = sys.stdout.isatty()
        self.t0 = time.time()
        self.s0 = 0

    def start(self, step: int) -> None:
        """The rate counts from here (a resumed run's first step)."""
        self.s0, self.t0 = step, time.time()

    def update(self, step: int, loss: float, lr: float) -> None:
        done = step - self.s0
        rate = done / max(time.time() - self.t0, 1e-9)
        eta = (self.total - step) / max(rate, 1e-9)
        line = (f"step {step}/{self.total}  loss {loss:.4f}  lr {lr:.2e}  {rate:.3f} it/s  "
                f"{1 / max(rate, 1e-9):.2f} s/it  ETA {int(eta // 3600)}h{int(eta % 3600 // 60):02d}m")
        if self.tty:
            print("\r" + line + "   ", end="", flush=True)
        elif step % self.every == 0 or step == self.total:
            print(line, flush=True)

    def newline(self) -> None:
        if self.tty:
            print(flush=True)


# --------------------------------------------------------------------------- stages


def build_stage(args, device) -> tuple[nn.Module, object, object]:
    """(model, train dataset, val dataset) for the stage."""
    export = data.SimExport(args.data)
    size120 = data.parse_size(args.size)
    size60 = data.parse_size(args.size60) or size120
    if args.stage == "flow":
        model = flow_train.build_pwc(args.pwc)
        if args.init:
            sd, cfg = load_init(Path(args.init))
            if cfg["stage"] != "flow" or cfg["pwc"] != args.pwc:
                raise SystemExit(f"--init {args.init} is not a PWC-Net {args.pwc} flow run")
            model.load_state_dict(sd, strict=True)
        if size120 or size60:
            raise SystemExit("the flow stage trains on crops (--crop) of the export's full-size images")
        train_set, val_sets = flow_train.build_datasets(args, export)
        return model.to(device), train_set, val_sets
    if args.stage == "seg":
        model = build_model().train()
        if args.init and args.init_weights:
            raise SystemExit("seg: --init (a run) or --init-weights (a safetensors file), not both")
        if args.init:
            sd, _ = load_init(Path(args.init))
            model.load_state_dict(sd, strict=True)
        if args.init_weights:
            model.load_state_dict(load_seg_weights(Path(args.init_weights)), strict=True)
        crop = data.parse_size(args.crop)
        if crop and size120:
            raise SystemExit("seg: --crop cuts windows of the export's full images; give --crop or --size, not both")
        scales = parse_scales(args.scales)
        train_set = data.SegDataset(export, "train", args.val_fraction, size120, augment=True,
                                    jitter=args.jitter, seed=args.seed, crop=crop, scales=scales,
                                    rare_crop=args.rare_crop)
        val_set = data.SegDataset(export, "val", args.val_fraction, size120)
        return model.to(device), train_set, val_set
    if args.stage == "tight":
        if not args.init:
            raise SystemExit("stage tight needs --init: a seg run (the frozen segmentation network)")
        sd, cfg = load_init(Path(args.init))
        if cfg["stage"] != "seg":
            raise SystemExit(f"--init {args.init} is a {cfg['stage']} run; stage tight starts from a seg run")
        seg = build_model()
        seg.load_state_dict(sd, strict=True)
        args.mode = "tightly"
        model = dual.DualTightly(seg, dual.LightPyramid(), dual.TightFlow(), None, None)
        for level in range(dual.TIGHT_FINEST, dual.TIGHT_COARSEST + 1):  # start at stage I's zero flow
            nn.init.zeros_(getattr(model.flow, f"predict_flow{level}").weight)
            nn.init.zeros_(getattr(model.flow, f"predict_flow{level}").bias)
        train_set = data.PairDataset(export, "train", args.val_fraction, size120, size60, augment=True,
                                     jitter=args.jitter, seed=args.seed, with_flow=True)
        val_set = data.PairDataset(export, "val", args.val_fraction, size120, size60, with_flow=True)
        return model.to(device), train_set, val_set
    seg = build_model()
    ffm60 = build_ffm(args.ffm60, LIGHT_CHANNELS, NUM_CLASSES, args.ffm_mid)
    ffm120 = build_ffm(args.ffm120, NUM_CLASSES, NUM_CLASSES, args.ffm_mid)
    if not args.init:
        raise SystemExit(f"stage {args.stage} needs --init (a seg or tight run for ffm, an ffm run for finetune, "
                         "or an exported dual .safetensors file for either)")
    sd, cfg = load_init(Path(args.init))
    args.mode = {"seg": "loosely", "tight": "tightly"}.get(cfg["stage"]) or cfg.get("mode") or "loosely"
    if args.mode == "tightly":
        if args.flow_run:
            raise SystemExit("--flow-run: a tightly coupled model (--init from a tight run) has its own flow decoders")
        model = dual.DualTightly(seg, dual.LightPyramid(), dual.TightFlow(), ffm60, ffm120)
    else:
        if args.flow_run and args.stage != "ffm":
            raise SystemExit("--flow-run is for the ffm stage; finetune takes the PWC-Net from its --init")
        if args.flow_run:
            flow_sd, args.flow_pwc = pwc_from_flow_run(Path(args.flow_run))
        else:
            args.flow_pwc = cfg.get("flow_pwc")
        pwc = flow_train.build_pwc(args.flow_pwc) if args.flow_pwc else None
        model = dual.DualLoosely(seg, ffm60, ffm120, flow=pwc, flow_scale=args.flow_scale)
    if cfg["stage"] in ("seg", "tight"):
        if args.stage == "finetune":
            raise SystemExit(f"finetune starts from an ffm run (--init), not a {cfg['stage']} run")
        if cfg["stage"] == "seg":
            seg.load_state_dict(sd, strict=True)
            if model.flow is not None:
                model.flow.load_state_dict(flow_sd, strict=True)
        else:  # everything but the fusion modules, which this stage trains
            missing, unexpected = model.load_state_dict(sd, strict=False)
            stray = [k for k in missing if not k.startswith(("ffm60.", "ffm120."))] + list(unexpected)
            if stray:
                raise SystemExit(f"--init {args.init}: not a tight run's state dict ({stray[:5]})")
    elif cfg["stage"] in ("ffm", "finetune"):
        if (cfg["ffm60"], cfg["ffm120"], cfg["ffm_mid"]) != (args.ffm60, args.ffm120, args.ffm_mid):
            raise SystemExit(f"--init has FFMs {cfg['ffm60']}/{cfg['ffm120']} mid {cfg['ffm_mid']}")
        if args.flow_run:  # a PWC-Net added to a model without one: its FFMs retrained on the flow
            if cfg.get("flow_pwc"):
                raise SystemExit(f"--flow-run: --init {args.init} has a PWC-Net already")
            missing, unexpected = model.load_state_dict(sd, strict=False)
            stray = [k for k in missing if not k.startswith("flow.")] + list(unexpected)
            if stray:
                raise SystemExit(f"--init {args.init}: not a loosely coupled state dict ({stray[:5]})")
            model.flow.load_state_dict(flow_sd, strict=True)
        else:
            if cfg.get("flow_scale", dual.FLOW_SCALE) != args.flow_scale:
                raise SystemExit(f"--init ran its PWC-Net at --flow-scale {cfg.get('flow_scale')}, not {args.flow_scale}")
            model.load_state_dict(sd, strict=True)
    else:
        raise SystemExit(f"--init {args.init} is a {cfg['stage']} run; {args.stage} starts from a seg, tight or ffm run")
    has_flow = args.mode == "tightly" or model.flow is not None
    if args.flow is None:
        args.flow = "model" if has_flow else "none"
    if args.flow == "model" and not has_flow:
        raise SystemExit("--flow model: this loosely coupled model has no flow network; give the ffm stage a "
                         "PWC-Net with --flow-run FLOW_RUN, or use --flow none or gt")
    with_flow = args.flow == "gt"
    train_set = data.PairDataset(export, "train", args.val_fraction, size120, size60, augment=True,
                                 jitter=args.jitter, seed=args.seed, with_flow=with_flow)
    val_set = data.PairDataset(export, "val", args.val_fraction, size120, size60, with_flow=with_flow)
    return model.to(device), train_set, val_set


def load_seg_weights(path: Path) -> dict[str, Tensor]:
    """The segmentation network of a safetensors file (`export --seg-out`: torchvision's names; or a
    dual file, `export --dual-out`: its `seg.` tensors), as f32."""
    _, sd = read_safetensors(path, "--init-weights")
    return split_prefix(sd, "seg.") if any(k.startswith("seg.") for k in sd) else sd


def parse_scales(text: str | None) -> tuple[float, float]:
    if not text:
        return (1.0, 1.0)
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise SystemExit(f"--scales {text!r}: expected MIN,MAX, e.g. 0.5,1.25")
    if not 0 < lo <= hi:
        raise SystemExit(f"--scales {text!r}: need 0 < MIN <= MAX")
    return lo, hi


def pwc_from_flow_run(run: Path) -> tuple[dict[str, Tensor], str]:
    """A flow run's PWC-Net for the loosely coupled dual model: (its state dict, its configuration
    name). The flow stage trains in ptlflow's convention (BGR input) and the dual model feeds the
    network RGB (`dual.py`), so the first convolution's input channels are reversed: the same
    function of the same image.

    `run` may also be an exported loosely coupled dual file with a PWC-Net (`semshare.flow =
    pwc`, e.g. `models/loosely_pwc_bottleneck.safetensors`): its `flow.` tensors, already in the
    dual model's RGB order, so that a shipped flow network can be put on a retrained
    segmentation network without its flow run."""
    if run.suffix == ".safetensors":
        return pwc_from_dual_file(run)
    sd, cfg = load_init(run)
    if cfg["stage"] != "flow":
        raise SystemExit(f"--flow-run {run} is a {cfg['stage']} run, not a flow run")
    sd = dict(sd)
    sd["conv1a.0.weight"] = sd["conv1a.0.weight"].flip(1)
    return sd, cfg["pwc"]


def pwc_from_dual_file(path: Path) -> tuple[dict[str, Tensor], str]:
    """The PWC-Net of an exported loosely coupled dual file: (its `flow.` state dict in f32, its
    configuration name)."""
    meta, sd = read_safetensors(path, "--flow-run")
    if meta.get("semshare.mode") != "loosely" or meta.get("semshare.flow") != "pwc":
        raise SystemExit(f"--flow-run {path}: not a loosely coupled dual file with a PWC-Net "
                         f"(semshare.mode = {meta.get('semshare.mode')!r}, semshare.flow = {meta.get('semshare.flow')!r})")
    flow = split_prefix(sd, "flow.")
    name = flow_train.pwc_config_of(flow)
    if name is not None:
        return flow, name
    raise SystemExit(f"--flow-run {path}: its flow. tensors are neither PWC-Net configuration (lite, nvlabs)")


def trainable(model: nn.Module, args, step: int, steps: int) -> tuple[list[nn.Parameter], str]:
    """The parameters this step trains and the phase name; sets train / eval modes."""
    if args.stage in ("seg", "flow"):
        model.train()
        return list(model.parameters()), args.stage
    if args.stage == "tight":
        model.eval()  # the segmentation network keeps its statistics
        model.light.train()
        model.flow.train()
        return list(model.light.parameters()) + list(model.flow.parameters()), "tight"
    if args.stage == "finetune":
        model.train()
        return list(model.seg.parameters()) + list(model.ffm60.parameters()) + list(model.ffm120.parameters()), "all"
    model.eval()  # frozen BN statistics everywhere but the module being trained
    if step < steps // 2:
        model.ffm60.train()
        return list(model.ffm60.parameters()), "ffm60"
    model.ffm120.train()
    return list(model.ffm120.parameters()), "ffm120"


def phase_lr(args, step: int, steps: int) -> float:
    """Poly (power 0.9); the ffm stage restarts the schedule for its second module."""
    if args.stage in ADAM_STAGES:  # halved at 1/3, 2/3 and 5/6 (the paper's 100K, 200K, 250K of 300K)
        return args.lr * 0.5 ** sum(step >= steps * f for f in (1 / 3, 2 / 3, 5 / 6))
    if args.stage == "ffm":
        half = steps // 2
        start, length = (0, half) if step < half else (half, steps - half)
        return args.lr * (1 - (step - start) / max(length, 1)) ** 0.9
    return args.lr * (1 - step / max(steps, 1)) ** 0.9


def class_weights(export: data.SimExport, val_fraction: float, kind: str | None) -> Tensor | None:
    """Cross-entropy class weights from the training split's label frequencies p_c (both cameras):
    `enet` = 1 / ln(1.02 + p_c) (Paszke et al., ENet), which caps the weight of a class that
    never occurs at 1 / ln 1.02 ≈ 50; None for `none`."""
    if kind in (None, "none"):
        return None
    if kind not in ("enet", "sqrt"):
        raise SystemExit(f"--class-weights {kind!r}: none, enet or sqrt")
    counts = np.zeros(NUM_CLASSES, np.int64)
    for sample in export.split("train", val_fraction):
        for cam in ("120", "60"):
            lab = data.read_png(export.path(sample.stem, f"{cam}_labels.png"))
            counts += np.bincount(lab[lab != data.IGNORE_INDEX].ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
    freq = counts / max(counts.sum(), 1)
    if kind == "enet":
        weights = 1.0 / np.log(1.02 + freq)
    else:
        weights = sqrt_weights(freq)
    print(f"class weights ({kind}): " + ", ".join(f"{c} {w:.2f} ({f:.2%})" for c, w, f in zip(data.CLASSES, weights, freq)),
          flush=True)
    return torch.tensor(weights, dtype=torch.float32)


def sqrt_weights(freq: np.ndarray, cap: float = 5.0) -> np.ndarray:
    """1 / sqrt(p_c), scaled so that the average weight of a pixel is 1 (sum_c p_c w_c = 1), then
    clipped to [1 / cap, cap]: milder than ENet's (whose rare classes weigh ~20x the background,
    which over-predicted them); a class that never occurs gets the cap."""
    freq = np.asarray(freq, np.float64)
    w = np.where(freq > 0, 1.0 / np.sqrt(np.maximum(freq, 1e-12)), 0.0)
    norm = float((freq * w).sum())
    w = np.where(freq > 0, w / max(norm, 1e-12), cap)
    return np.clip(w, 1.0 / cap, cap)


def segmentation_loss(logits: Tensor, target: Tensor, args) -> Tensor:
    """Cross-entropy over the labelled pixels (class weights `--class-weights`); with `--ohem F`,
    the mean over the hardest fraction F of them only (online hard example mining: the pixels the
    network already gets right stop dominating the gradient; at least OHEM_MIN_KEPT pixels)."""
    if logits.shape[-2:] != target.shape[-2:]:
        logits = up(logits, target)
    if not args.ohem:
        return F.cross_entropy(logits, target, weight=args.ce_weights, ignore_index=data.IGNORE_INDEX)
    per_pixel = F.cross_entropy(logits, target, weight=args.ce_weights, ignore_index=data.IGNORE_INDEX,
                                reduction="none").flatten()
    per_pixel = per_pixel[target.flatten() != data.IGNORE_INDEX]
    if per_pixel.numel() == 0:
        return logits.sum() * 0.0
    keep = min(per_pixel.numel(), max(int(per_pixel.numel() * args.ohem), OHEM_MIN_KEPT))
    return per_pixel.topk(keep, sorted=False).values.mean()


def loss_for(model, maps, batch, args, phase: str) -> Tensor:
    if args.stage == "flow":
        return flow_train.loss(model, batch, args.flow_loss)
    if args.stage == "tight":
        return tight_loss(tight_forward(model, maps, batch, frozen_seg=True, frozen_flow=False), batch)
    if args.stage == "seg":
        x, y = batch
        return segmentation_loss(model(x)["out"], y, args)
    out = dual_forward(model, maps, batch, frozen_seg=args.stage == "ffm", detach60=phase == "ffm120")
    loss60 = segmentation_loss(out["logits60"], batch["lab60"], args)
    loss120 = segmentation_loss(out["logits120"], batch["lab120"], args)
    if phase == "ffm60":
        return loss60
    if phase == "ffm120":
        return loss120
    return args.loss60_weight * loss60 + loss120


def tight_loss(front: dict[str, Tensor], batch: dict[str, Tensor]) -> Tensor:
    """The flow stage's multi-scale EPE (`flow_train.LEVEL_WEIGHTS`, summed over the valid pixels
    of each level, per image) for the tightly coupled decoders' levels 4..2."""
    loss = batch["flow"].new_zeros(())
    for level, pred in front["flow_levels"].items():
        gt, valid = flow_train.multiscale_gt(batch["flow"], batch["flow_valid"], level, tuple(pred.shape[-2:]))
        epe = torch.linalg.vector_norm(pred - gt, dim=1)
        loss = loss + flow_train.LEVEL_WEIGHTS[level] * (epe * valid).sum()
    return loss / batch["flow"].shape[0]


def full_resolution_flow(flow: Tensor, size: tuple[int, int]) -> Tensor:
    """A flow grid (B, 2, hf, wf; values in its own pixels) at (H, W), in full-resolution pixels:
    bilinear at the pixel centres (align_corners=False, as `sharing.flow_at`)."""
    hf, wf = flow.shape[-2:]
    up_flow = F.interpolate(flow, size=size, mode="bilinear", align_corners=False)
    return up_flow * torch.tensor([size[1] / wf, size[0] / hf], dtype=flow.dtype, device=flow.device).view(1, 2, 1, 1)


@torch.no_grad()
def evaluate_tight(model, maps, val_set, args, device) -> dict[str, dict]:
    """AEPE of the tightly coupled flow over the valid CAM-60 pixels at full resolution, next to
    zero flow's (the homography alone), as `flow_train.evaluate` reports the PWC-Net's."""
    model.eval()
    sums = flow_train.AepeSums()
    for i, batch in enumerate(DataLoader(val_set, batch_size=1, shuffle=False, num_workers=args.workers)):
        if args.val_limit and i >= args.val_limit:
            break
        batch = {k: v.to(device) for k, v in batch.items()}
        flow = full_resolution_flow(tight_forward(model, maps, batch, True, True)["flow"], tuple(batch["flow"].shape[-2:]))
        sums.add(flow[0], batch["flow"][0], batch["flow_valid"][0])
    return {"sim": sums.report()}


@torch.no_grad()
def evaluate(model, maps, val_set, args, device) -> dict[str, dict]:
    if args.stage == "flow":
        return flow_train.evaluate(model, val_set, args.val_limit, device)
    if args.stage == "tight":
        return evaluate_tight(model, maps, val_set, args, device)
    model.eval()
    loader = DataLoader(val_set, batch_size=1, shuffle=False, num_workers=args.workers)
    confs: dict[str, Tensor] = {}

    def add(name: str, pred: Tensor, target: Tensor, mask: Tensor | None = None) -> None:
        c = confusion(pred, target, mask)
        confs[name] = confs.get(name, 0) + c

    for i, batch in enumerate(loader):
        if args.val_limit and i >= args.val_limit:
            break
        if args.stage == "seg":
            x, y = batch
            pred = model(x.to(device))["out"].argmax(1).cpu()
            add("cam120" if val_set.items[i][1] == "120" else "cam60", pred, y)
            add("all", pred, y)
            continue
        batch = {k: v.to(device) for k, v in batch.items()}
        out = dual_forward(model, maps, batch, frozen_seg=True, detach60=False)
        lab60, lab120 = batch["lab60"], batch["lab120"]
        ol = overlap_full(maps, batch, out.get("flow"))
        pred60 = up(out["logits60"], lab60).argmax(1)
        pred120 = up(out["logits120"], lab120).argmax(1)
        base120 = up(out["seg_logits120"], lab120).argmax(1)
        base60 = model.seg(batch["img60"])["out"].argmax(1)
        add("cam60", pred60, lab60)
        add("cam120", pred120, lab120)
        add("cam120_ol", pred120, lab120, ol)
        add("baseline_cam60", base60, lab60)
        add("baseline_cam120_ol", base120, lab120, ol)
    return {name: iou_report(c) for name, c in confs.items()}


@torch.no_grad()
def recalibrate_bn(model: nn.Module, train_set, maps: SharingMaps, args, device, epoch: int) -> None:
    """Precise batch norm: the running statistics become the plain average over `--bn-recal`
    training batches with the current weights. torchvision's MobileNetV3 tracks them with momentum
    0.01, which lags far behind weights trained from scratch (all-background predictions in eval
    mode after 300 steps, 11 % → 45 % mIoU after recalibration). Only the stages that train the
    segmentation network do it (`ffm` keeps the frozen network's statistics)."""
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    if not bns or not args.bn_recal or args.stage not in ("seg", "finetune"):
        return
    momenta = [b.momentum for b in bns]
    for b in bns:
        b.reset_running_stats()
        b.momentum = None  # cumulative average
    model.train()
    order = epoch_order(len(train_set), args.seed + 1, epoch)[:args.bn_recal * args.batch]
    for batch in DataLoader(Subset(train_set, order), batch_size=args.batch, num_workers=args.workers):
        if args.stage == "seg":
            model(batch[0].to(device))
        else:
            dual_forward(model, maps, {k: v.to(device) for k, v in batch.items()}, frozen_seg=False, detach60=False)
    for b, m in zip(bns, momenta):
        b.momentum = m


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 100_003 + epoch)).tolist()


class Probe:
    """`--minutes`: times PROBE_STEPS training steps (the intervals between consecutive steps of one
    epoch, after the first two steps of the run: not the validations, not a loader's start) and
    then gives the number of steps that fit the budget at that rate."""

    def __init__(self, minutes: float, device) -> None:
        self.minutes = minutes
        self.device = device
        self.last: float | None = None
        self.timed = 0
        self.seconds = 0.0
        self.steps_seen = 0

    def epoch_start(self) -> None:
        self.last = None

    def step_done(self, step: int) -> int | None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        now = time.time()
        self.steps_seen += 1
        if self.last is not None and self.steps_seen > 2:
            self.seconds += now - self.last
            self.timed += 1
        self.last = now
        if self.timed < PROBE_STEPS:
            return None
        per_step = self.seconds / self.timed
        fit = max(step + 1, int(self.minutes * 60 / per_step))
        print(f"\n--minutes {self.minutes:g}: {per_step:.3f} s/step → {fit} steps", flush=True)
        return fit


def run(args) -> int:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    run_dir = Path(args.run)
    run_dir.mkdir(parents=True, exist_ok=True)
    last = run_dir / "last.pt"
    model, train_set, val_set = build_stage(args, device)  # resolves args.mode, args.flow
    config = {k: v for k, v in vars(args).items() if k not in ("threads", "device", "workers", "log_every")}
    args.ce_weights = class_weights(data.SimExport(args.data), args.val_fraction, args.class_weights)
    if args.ce_weights is not None:
        args.ce_weights = args.ce_weights.to(device)
    maps = SharingMaps(args.flow)
    steps_per_epoch = len(train_set) // args.batch
    if steps_per_epoch == 0:
        raise SystemExit(f"{len(train_set)} training items is less than one batch of {args.batch}")
    steps = args.steps or args.epochs * steps_per_epoch
    config["steps"] = steps
    if args.stage in ADAM_STAGES:
        optimizer = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    else:
        optimizer = torch.optim.SGD(model.parameters(), lr=args.lr, momentum=0.9, weight_decay=args.weight_decay)
    step, history = 0, []
    probed = not args.minutes  # --minutes: the step count is set after timing PROBE_STEPS steps
    if last.exists():
        ckpt = torch.load(last, map_location=device, weights_only=False)
        keys = (set(ckpt["config"]) | set(config)) - {"steps", "probed", *RESUMABLE_CHANGES}
        # a key an older version did not write is None (or, for `mode`, what it always was)
        old = {k: ckpt["config"].get(k, COMPAT_DEFAULTS.get((args.stage, k))) for k in keys}
        new = {k: config.get(k) for k in keys}
        if old != new:
            diff = {k: (old.get(k), new.get(k)) for k in set(old) | set(new) if old.get(k) != new.get(k)}
            raise SystemExit(f"{last} was made by another command: {diff}; use a new --run")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, history = ckpt["step"], ckpt["history"]
        if args.minutes:  # the run's length was set by its probe, not by this command's options
            steps = config["steps"] = ckpt["config"]["steps"]
            probed = ckpt["config"].get("probed", False)
        print(f"resumed {last} at step {step}/{steps}", flush=True)
    else:
        (run_dir / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    n_val = sum(len(v) for v in val_set.values()) if isinstance(val_set, dict) else len(val_set)
    print(f"stage {args.stage}: {len(train_set)} train / {n_val} val items, batch {args.batch}, "
          f"{steps_per_epoch} steps/epoch, {steps} steps{' (until the probe)' if not probed else ''}, "
          f"device {device}{' (mixed precision)' if args.amp else ''}, {args.threads} thread(s)", flush=True)
    scaler = torch.amp.GradScaler("cuda", enabled=args.amp)
    probe = None if probed else Probe(args.minutes, device)

    def checkpoint(reason: str) -> None:
        save_checkpoint(last, {"config": config, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                               "step": step, "history": history, "saved": time.time(), "reason": reason,
                               "stage": args.stage})

    stop = Stop()
    progress = Progress(steps, args.log_every)
    progress.start(step)
    while step < steps:
        epoch, offset = divmod(step, steps_per_epoch)
        train_set.epoch = epoch
        if probe is not None:
            probe.epoch_start()
        order = epoch_order(len(train_set), args.seed, epoch)[offset * args.batch:steps_per_epoch * args.batch]
        loader = DataLoader(Subset(train_set, order), batch_size=args.batch, shuffle=False,
                            num_workers=args.workers, drop_last=True)
        for batch in loader:
            params, phase = trainable(model, args, step, steps)
            active = {id(p) for p in params}
            for p in model.parameters():
                p.requires_grad_(id(p) in active)
            lr = phase_lr(args, step, steps)
            for group in optimizer.param_groups:
                group["lr"] = lr
            if args.stage == "seg":
                batch = [t.to(device) for t in batch]
            else:
                batch = {k: v.to(device) for k, v in batch.items()}
            with torch.autocast(device.type, dtype=torch.float16, enabled=args.amp):
                loss = loss_for(model, maps, batch, args, phase)
            if not torch.isfinite(loss):
                raise SystemExit(f"loss is {loss.item()} at step {step}")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            step += 1
            if probe is not None and (fit := probe.step_done(step)) is not None:
                steps = progress.total = config["steps"] = fit
                config["probed"], probe = True, None
            progress.update(step, loss.item(), lr)
            if step % args.log_every == 0:
                log_json(run_dir, {"step": step, "loss": loss.item(), "lr": lr, "phase": phase, "time": time.time()})
            if stop.signum is not None:
                checkpoint(f"signal {stop.signum}")
                progress.newline()
                print(f"checkpointed step {step} to {last}", flush=True)
                return 128 + stop.signum
            if step % args.ckpt_every == 0:
                checkpoint("periodic")
            if step >= steps or step % steps_per_epoch == 0:
                break
        progress.newline()
        if step < steps and (epoch + 1) % args.val_every:
            checkpoint("periodic")  # validated (and the statistics recomputed) every --val-every epochs
            continue
        recalibrate_bn(model, train_set, maps, args, device, epoch)
        reports = evaluate(model, maps, val_set, args, device)
        record = {"step": step, "epoch": step / steps_per_epoch, "val": reports}
        history.append(record)
        log_json(run_dir, record)
        for name, rep in reports.items():
            text = format_report(name, rep) if "iou" in rep else f"{name}: {rep}"
            print(f"[epoch {step / steps_per_epoch:.2f}] {text}", flush=True)
        checkpoint("epoch")
        shutil.copyfile(last, run_dir / "epoch.pt")  # the latest validated state, e.g. for --init mid-run
    (run_dir / "final.json").write_text(json.dumps(history[-1] if history else {}, indent=2) + "\n")
    print(f"done: {steps} steps; checkpoint {last}", flush=True)
    return 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=("seg", "ffm", "finetune", "flow", "tight"))
    p.add_argument("--data", required=True, help="a `semshare sim export` folder")
    p.add_argument("--run", required=True, help="run directory (checkpoints, log.jsonl); rerun to resume")
    p.add_argument("--init", help="previous stage's run directory or checkpoint (tight: a seg run; ffm: a seg run, "
                                  "or a tight run for the tightly coupled model; finetune: an ffm run; ffm and finetune: "
                                  "also an exported dual .safetensors file, e.g. a shipped model)")
    p.add_argument("--size", help="CAM-120 training size WxH (default: the export's)")
    p.add_argument("--size60", help="CAM-60 training size WxH (default: --size, or the export's)")
    p.add_argument("--epochs", type=int, help="epochs (default per stage)")
    p.add_argument("--steps", type=int, help="total steps (overrides --epochs)")
    p.add_argument("--batch", type=int)
    p.add_argument("--lr", type=float, help="initial learning rate (poly schedule, power 0.9)")
    p.add_argument("--weight-decay", type=float, default=4e-5)
    p.add_argument("--jitter", type=float, default=0.2, help="colour jitter strength")
    p.add_argument("--val-fraction", type=float, default=0.1, help="share of scenes held out for validation")
    p.add_argument("--val-limit", type=int, default=0, help="validate on at most this many items (0: all)")
    p.add_argument("--ffm60", choices=FFM_TYPES, default="bottleneck")
    p.add_argument("--ffm120", choices=FFM_TYPES, default="bottleneck")
    p.add_argument("--ffm-mid", type=int, default=32, help="hidden channels of residual / bottleneck FFMs")
    p.add_argument("--flow", choices=("none", "gt", "model"),
                   help="correspondence after the homography: none (stage I only; the loosely coupled default), "
                        "the exact gt flow, or the model's own frozen flow network (the tightly coupled default)")
    p.add_argument("--pwc", choices=("lite", "nvlabs"), default="lite", help="flow: the PWC-Net configuration")
    p.add_argument("--flow-run", help="ffm, loosely coupled: a flow run (or an exported loosely coupled dual "
                                      ".safetensors file with a PWC-Net) whose PWC-Net becomes the model's frozen "
                                      "flow network (then --flow model is the default)")
    p.add_argument("--flow-scale", type=float, default=dual.FLOW_SCALE,
                   help="loosely coupled with a PWC-Net: its working scale of the CAM-60 image (semshare.flow_scale)")
    p.add_argument("--flow-loss", choices=("sup", "unsup", "semantic"), default="sup",
                   help="flow: multi-scale EPE, then (--init) the unsupervised, then the semantic loss")
    p.add_argument("--flow-data", default="sim,datasim", help="flow: sim (the export's pairs) and/or datasim")
    p.add_argument("--crop", help="flow: training crop WxH (multiples of 64; default 448x256); seg: train on "
                                  "windows of the export's full images, resampled to WxH (see --scales, --rare-crop)")
    p.add_argument("--scales", help="seg with --crop: crop pixels per export pixel, drawn uniformly from MIN,MAX "
                                    "(e.g. 0.5,1.25 on a 960x604 export: from the whole image halved to the "
                                    "daemon's object sizes and a little beyond; default 1,1)")
    p.add_argument("--rare-crop", type=float, default=0.0,
                   help="seg with --crop: probability that a crop is centred on a pixel of a rare class "
                        "(person, barrier, cycle) present in the image")
    p.add_argument("--class-weights", choices=("none", "enet", "sqrt"), default="none",
                   help="seg / ffm / finetune: cross-entropy class weights from the training labels' frequencies "
                        "(enet: 1 / ln(1.02 + p); sqrt: 1 / sqrt(p), normalised to a mean pixel weight of 1 and "
                        "clipped to [0.2, 5]); the rare classes (barrier, cycle: under 1 %% of the pixels)")
    p.add_argument("--ohem", type=float, default=0.0,
                   help="seg / ffm / finetune: average the cross-entropy over the hardest fraction F of the "
                        "labelled pixels of each batch only (0: all pixels)")
    p.add_argument("--loss60-weight", type=float,
                   help="finetune: weight of the CAM-60 loss against the CAM-120 loss's 1 (default 1): the "
                        "segmentation network is shared, so this trades one camera's mIoU for the other's")
    p.add_argument("--init-weights", help="seg: start from the segmentation network of a safetensors file "
                                          "(export --seg-out, or a dual file's seg. tensors), e.g. a shipped model")
    p.add_argument("--minutes", type=float,
                   help="train for about this many minutes: the step count is set by timing the first steps "
                        "(overrides --epochs / --steps; validation adds to it)")
    p.add_argument("--no-amp", action="store_true", help="cuda: train in f32 (default: mixed precision, f16 autocast)")
    p.add_argument("--bn-recal", type=int, default=16,
                   help="seg / finetune: recompute the batch-norm statistics over this many training batches "
                        "before each validation and checkpoint at an epoch's end (0: off)")
    p.add_argument("--val-every", type=int, default=1,
                   help="validate (after the batch-norm recalibration) every N epochs and at the end")
    p.add_argument("--ckpt-every", type=int, default=50, help="checkpoint every N steps")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    args = p.parse_args(argv)
    defaults = STAGE_DEFAULTS[args.stage]
    if args.stage == "flow" and not args.crop:
        args.crop = "448x256"
    if args.stage not in ("seg", "flow") and args.crop:
        p.error(f"--crop is for the seg and flow stages, not {args.stage}")
    if args.stage != "seg" and any(getattr(args, key) for key in SEG_ONLY):
        p.error("--scales, --rare-crop and --init-weights are for the seg stage")
    if args.stage == "seg" and (args.scales or args.rare_crop) and not args.crop:
        p.error("--scales and --rare-crop need --crop")
    if not 0 <= args.rare_crop <= 1:
        p.error(f"--rare-crop {args.rare_crop}: a probability in [0, 1]")
    if args.val_every < 1:
        p.error(f"--val-every {args.val_every}: at least 1")
    if not 0 <= args.ohem <= 1:
        p.error(f"--ohem {args.ohem}: a fraction in [0, 1]")
    if args.loss60_weight is not None and args.stage != "finetune":
        p.error(f"--loss60-weight is for the finetune stage, not {args.stage}")
    if args.loss60_weight is not None and not args.loss60_weight > 0:
        p.error(f"--loss60-weight {args.loss60_weight}: must be positive")
    if args.stage == "finetune" and args.loss60_weight is None:
        args.loss60_weight = 1.0
    if args.minutes is not None and not args.minutes > 0:
        p.error(f"--minutes {args.minutes}: must be positive")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {args.device}: this PyTorch sees no CUDA device")
    args.amp = args.device.startswith("cuda") and not args.no_amp
    del args.no_amp
    args.lr = args.lr if args.lr is not None else defaults["lr"]
    args.batch = args.batch or defaults["batch"]
    args.epochs = args.epochs or defaults["epochs"]
    args.mode = None  # ffm / finetune: loosely or tightly, from the --init chain (build_stage)
    args.flow_pwc = None  # ffm / finetune, loosely coupled: the PWC-Net configuration of --flow-run
    if not 0 < args.flow_scale <= 1:
        p.error(f"--flow-scale {args.flow_scale}: must be in (0, 1]")
    if args.stage == "seg":
        args.ffm60 = args.ffm120 = None
        args.ffm_mid = None
        args.flow = "none"
    if args.stage in ("seg", "flow", "tight"):
        args.flow_run = args.flow_scale = None
    if args.stage in ("flow", "tight"):
        args.ffm60 = args.ffm120 = args.ffm_mid = None
        args.flow = None
        args.class_weights = None
    else:
        for key in FLOW_ONLY:
            setattr(args, key, None)
    if args.stage in ("flow", "tight"):
        args.ohem = None
    return args


def main(argv: list[str] | None = None) -> None:
    sys.exit(run(parse_args(argv)))


if __name__ == "__main__":
    main()
