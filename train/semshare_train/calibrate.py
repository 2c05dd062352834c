"""Per-class logit offsets fitted on a calibration split: post-hoc class balancing.

A network trained on pixels of which 0.2 % are barrier predicts barrier rarely: on the 2026-12-18
baseline's CAM-60 test split, barrier recall 4.5 % at precision 65 %, cycle 37 % at 83 %, person
58 % at 72 % (`semshare_train.ceiling --pred`). Its rare-class scores rank pixels well but sit too
low against background's. Adding one constant per class to the final logits before the argmax
(post-hoc logit adjustment) trades precision for recall; the constants that maximise mIoU are
fitted here on a split rendered from a seed used nowhere in training or testing, and the model
files carry them:

- a segmentation file (torchvision's layout): added to `classifier.high_classifier.bias`, which
  goes into the logits unchanged (`low_classifier(low) + high_classifier(high)`);
- a dual-camera file: tensors `logit_bias60` / `logit_bias120` ([classes], f32), which the engine
  and the PyTorch reference add to each camera's final logits (the FFMs end in a ReLU, so no bias
  inside them can do it).

Input: the 1/8 logits that `semshared infer --logits-out` writes (`NNNN.safetensors`, tensor
`logits`, or `logits60` and `logits120`) and the split's label maps. The fit upsamples the logits as
the engine does (bilinear, `align_corners=False`; a per-class constant commutes with it) and runs
coordinate ascent on the split's pooled mIoU, background's offset held at 0.

    python -m semshare_train.calibrate fit --logits DIR --data /work/train-data/cal960 --camera 60 --json b60.json
    python -m semshare_train.calibrate apply --weights in.safetensors --bias60 b60.json --bias120 b120.json --out out.safetensors
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .ceiling import CLASSES, IGNORE, iou, read_labels, upsample_matrix

#: The range of the fitted offsets (logit units); the search grid's step, then a finer one.
BOUND = 6.0
STEPS = (0.25, 0.05)
SEG_BIAS = "classifier.high_classifier.bias"
#: The share of pixels on which the written file's labels must agree between the engine and
#: PyTorch (the shipped files: 100 %; a pixel within 1e-3 of a tie may flip).
MIN_AGREEMENT = 0.9999
DUAL_BIAS = {"60": "logit_bias60", "120": "logit_bias120"}


def read_logits(path: Path, camera: str) -> np.ndarray:
    from safetensors.numpy import load_file

    tensors = load_file(str(path))
    for name in (f"logits{camera}", "logits"):
        if name in tensors:
            t = tensors[name]
            if t.ndim != 4 or t.shape[0] != 1 or t.shape[1] != len(CLASSES):
                raise ValueError(f"{path}: {name} of shape {t.shape}, expected [1, {len(CLASSES)}, h, w]")
            return t[0].astype(np.float32)
    raise ValueError(f"{path}: neither logits{camera} nor logits among {sorted(tensors)}")


class Split:
    """A split's labelled pixels: their upsampled logits and their classes.

    `sources`: (folder of logits, camera) pairs, pooled into one confusion matrix (a segmentation
    network serves both cameras with one set of offsets). `every`: keep every n-th pixel of each
    row and column of the full-resolution maps (the fit's memory: 6 floats per kept pixel)."""

    def __init__(self, sources: list[tuple[Path, str]], data: Path, limit: int | None, every: int = 1) -> None:
        if every < 1:
            raise ValueError(f"--every {every}: expected at least 1")
        jobs = []
        for logits_dir, camera in sources:
            files = sorted(logits_dir.glob("*.safetensors"))
            if limit is not None:
                files = files[:limit]
            if not files:
                raise ValueError(f"{logits_dir}: no .safetensors logits")
            jobs += [(path, camera) for path in files]
        k = len(CLASSES)
        logits, truths = [], []
        for n, (path, camera) in enumerate(jobs):
            truth = read_labels(data / f"{path.stem}_{camera}_labels.png")
            low = read_logits(path, camera)
            big_h, big_w = truth.shape
            up = np.einsum("Hh,chw,Ww->HWc", upsample_matrix(low.shape[1], big_h)[::every], low,
                           upsample_matrix(low.shape[2], big_w)[::every], optimize=True).reshape(-1, k)
            t = truth[::every, ::every].reshape(-1)
            valid = t != IGNORE
            logits.append(up[valid].astype(np.float32))
            truths.append(t[valid].astype(np.int64))
            print(f"\r{n + 1}/{len(jobs)} logit maps", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        self.logits = np.concatenate(logits)
        self.truth = np.concatenate(truths)
        self.maps = len(jobs)

    def confusion(self, bias: np.ndarray) -> np.ndarray:
        k = len(CLASSES)
        pred = (self.logits + bias.astype(np.float32)).argmax(1)
        return np.bincount(self.truth * k + pred, minlength=k * k).reshape(k, k)

    def miou(self, bias: np.ndarray) -> float:
        return float(np.nanmean(iou(self.confusion(bias))))


def line_search(split: Split, bias: np.ndarray, c: int, grid: np.ndarray) -> np.ndarray:
    """The split's confusion matrix for every value of class `c`'s offset in `grid` (sorted), the
    other offsets as in `bias`: (len(grid), classes, classes), in one pass over the pixels.

    With the others fixed, a pixel is labelled `c` exactly when `bias[c] > t`, `t` the best other
    score minus its class-`c` logit, and otherwise the best other class `a`; so a histogram of
    (truth, a, the first grid value above t) and its running sum give every grid value's matrix."""
    k = len(CLASSES)
    scores = split.logits + bias.astype(np.float32)
    scores[:, c] = -np.inf
    other = scores.argmax(1)
    t = scores[np.arange(len(other)), other] - split.logits[:, c]
    first = np.searchsorted(grid, t, side="right")  # grid[first:] label the pixel c
    n = len(grid)
    hist = np.bincount((split.truth * k + other) * (n + 1) + first, minlength=k * k * (n + 1))
    hist = hist.reshape(k, k, n + 1)
    became_c = hist.cumsum(axis=2)[:, :, :n]  # [truth, a, i]: pixels labelled c at grid[i]
    out = np.broadcast_to(hist.sum(axis=2)[None], (n, k, k)).copy()
    out -= became_c.transpose(2, 0, 1)
    out[:, :, c] += became_c.sum(axis=1).T
    return out


def fit(split: Split, sweeps: int = 4) -> tuple[np.ndarray, float]:
    """Coordinate ascent on the pooled mIoU: each class's offset on a grid of STEPS[0] over
    ±BOUND, then on one of STEPS[1] around it; background's offset stays 0."""
    k = len(CLASSES)
    bias = np.zeros(k)
    best = split.miou(bias)
    for step in STEPS:
        for _ in range(sweeps):
            moved = False
            for c in range(1, k):
                if step == STEPS[0]:
                    grid = np.arange(-BOUND, BOUND + 1e-9, step)
                else:
                    grid = np.clip(bias[c] + np.arange(-8, 9) * step, -BOUND, BOUND)
                mious = np.array([np.nanmean(iou(m)) for m in line_search(split, bias, c, grid)])
                i = int(np.argmax(mious))
                if mious[i] > best + 1e-9:
                    best, moved = float(mious[i]), True
                    bias[c] = grid[i]
            if not moved:
                break
    if np.any(np.abs(bias) >= BOUND - 1e-9):
        print(f"warning: an offset reached the search bound ±{BOUND}: {bias.tolist()}", file=sys.stderr)
    return bias, split.miou(bias)


def table(split: Split, bias: np.ndarray) -> str:
    before, after = split.confusion(np.zeros(len(CLASSES))), split.confusion(bias)
    lines = ["| class | offset | IoU before | after | recall before | after |", "|---|---:|---:|---:|---:|---:|"]
    for c, name in enumerate(CLASSES):
        rec = [m[c, c] / max(m[c].sum(), 1) * 100 for m in (before, after)]
        lines.append(f"| {name} | {bias[c]:+.2f} | {iou(before)[c]:.1f} | {iou(after)[c]:.1f} | {rec[0]:.1f} | {rec[1]:.1f} |")
    lines.append(f"| **mIoU** | | **{np.nanmean(iou(before)):.2f}** | **{np.nanmean(iou(after)):.2f}** | | |")
    return "\n".join(lines)


def read_bias(path: Path) -> np.ndarray:
    doc = json.loads(path.read_text())
    bias = np.asarray(doc.get("bias"), dtype=np.float64)
    if bias.shape != (len(CLASSES),) or not np.all(np.isfinite(bias)):
        raise ValueError(f"{path}: 'bias' must be {len(CLASSES)} finite numbers, got {doc.get('bias')}")
    return bias


def apply(weights: Path, out: Path, bias60: Path | None, bias120: Path | None, bias: Path | None) -> None:
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(str(weights), framework="numpy") as f:
        tensors = {name: f.get_tensor(name) for name in f.keys()}
        metadata = dict(f.metadata() or {})
    if "semshare.mode" in metadata:
        if bias is not None:
            raise ValueError(f"{weights} is a dual-camera file: give --bias60 / --bias120, not --bias")
        for camera, path in (("60", bias60), ("120", bias120)):
            if path is not None:  # on top of offsets the file has: its logits were fitted with them
                name = DUAL_BIAS[camera]
                old = tensors.get(name, np.zeros(len(CLASSES), np.float32)).astype(np.float64)
                tensors[name] = (old + read_bias(path)).astype(np.float32)
    else:
        if bias is None or bias60 is not None or bias120 is not None:
            raise ValueError(f"{weights} is a segmentation file: give --bias (one camera's fit)")
        if SEG_BIAS not in tensors:
            raise ValueError(f"{weights}: no {SEG_BIAS}")
        old = tensors[SEG_BIAS]
        tensors[SEG_BIAS] = (old.astype(np.float64) + read_bias(bias)).astype(old.dtype)
    metadata["semshare.logit_bias"] = "fitted by semshare_train.calibrate"
    save_file(tensors, str(out), metadata=metadata)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit", help="fit the offsets of one camera on a calibration split")
    f.add_argument("--logits", type=Path, action="append", required=True,
                   help="a folder of NNNN.safetensors (`semshared infer --logits-out`); repeat with --camera to pool "
                        "cameras (a segmentation network's one set of offsets)")
    f.add_argument("--data", type=Path, required=True, help="the split's export (its NNNN_<camera>_labels.png)")
    f.add_argument("--camera", choices=("60", "120"), action="append", required=True,
                   help="the camera of each --logits, in order")
    f.add_argument("--limit", type=int, default=None, help="the first N maps of each --logits")
    f.add_argument("--every", type=int, default=2,
                   help="fit on every n-th pixel of each row and column (default 2: a quarter of the pixels)")
    f.add_argument("--json", type=Path, required=True, help="where the offsets go")
    e = sub.add_parser("score", help="a split's mIoU with given offsets (e.g. a test split)")
    e.add_argument("--logits", type=Path, required=True)
    e.add_argument("--data", type=Path, required=True)
    e.add_argument("--camera", choices=("60", "120"), required=True)
    e.add_argument("--bias", type=Path, required=True)
    a = sub.add_parser("apply", help="write a model file that carries the offsets (added to any it has)")
    a.add_argument("--weights", type=Path, required=True)
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--bias", type=Path, help="a segmentation file's offsets")
    a.add_argument("--bias60", type=Path, help="a dual-camera file's CAM-60 offsets")
    a.add_argument("--bias120", type=Path, help="a dual-camera file's CAM-120 offsets")
    a.add_argument("--check-dual", type=Path, nargs=2, metavar=("CAM120", "CAM60"),
                   help="then compare `semshared infer` on the written dual file with its PyTorch reference on a pair")
    a.add_argument("--check-image", type=Path, help="then the same for a segmentation file on one image")
    a.add_argument("--semshared", default="semshared", help="the semshared binary of the checks")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "fit":
            if len(args.logits) != len(args.camera):
                raise ValueError(f"{len(args.logits)} --logits but {len(args.camera)} --camera: one camera each")
            split = Split(list(zip(args.logits, args.camera)), args.data, args.limit, args.every)
            bias, best = fit(split)
            cameras = " + ".join(f"CAM-{c}" for c in args.camera)
            print(f"{cameras}, {split.maps} maps, {len(split.truth)} pixels (every {args.every}. pixel)")
            print(table(split, bias))
            args.json.write_text(json.dumps({"cameras": args.camera, "classes": list(CLASSES), "bias": bias.tolist(),
                                             "miou_before": split.miou(np.zeros(len(CLASSES))), "miou_after": best,
                                             "maps": split.maps, "data": str(args.data)}, indent=1))
        elif args.cmd == "score":
            split = Split([(args.logits, args.camera)], args.data, None)
            print(table(split, read_bias(args.bias)))
        else:
            apply(args.weights, args.out, args.bias60, args.bias120, args.bias)
            print(f"wrote {args.out}")
            if args.check_dual or args.check_image:
                from . import export  # imports torch: only the checks need it

                if args.check_dual:
                    share = export.check_dual_against_semshared(args.out, *args.check_dual, args.semshared, 2)
                else:
                    share = export.check_against_semshared(args.out, args.check_image, args.semshared, 2)
                if share < MIN_AGREEMENT:
                    print(f"error: semshared and PyTorch label {share:.4%} of the pixels alike on {args.out}, "
                          f"under {MIN_AGREEMENT:.2%}", file=sys.stderr)
                    return 1
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
