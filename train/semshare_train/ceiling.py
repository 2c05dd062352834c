"""What the segmentation head's output resolution leaves of each class, and where a model's misses go.

LR-ASPP computes its logits at 1/8 of the input (76 × 120 at 960 × 604) and upsamples them
bilinearly before the argmax. A class that is a few pixels wide (guardrails, cone tips, cycle
frames) may not survive that, however well the network learns. This tool measures it on an export
of `semshare sim export`, without any network:

- **resolution reference**: a predictor at output stride s whose score for each class in each cell
  is that class's share of the cell's labelled pixels (the ground truth averaged over the cell),
  upsampled as the network's logits are (bilinear, `align_corners=False`) and argmaxed. It is one
  feasible output of a stride-s head, so its IoU is a *lower bound* of what stride s allows: where it
  is high, the head's resolution is not what holds a class back.
- **thinness**: the share of a class's pixels that survive an erosion by a (2r+1)² square (r = 1, 2,
  4): a class whose pixels mostly vanish at r = 2 is at most ~5 pixels across.
- with `--pred`, a folder of predicted label maps (`NNNN_60.png` / `NNNN_120.png`, e.g. from
  `semshared infer --labels-out`): each class's IoU, recall and precision, and which classes its
  missed pixels were labelled as.

    python -m semshare_train.ceiling --data /work/train-data/test960 --limit 200 --camera 60
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

CLASSES = ("background", "road", "person", "car", "barrier", "cycle")
IGNORE = 255


def feature_size(n: int, stride: int) -> int:
    """The size of a stride-`stride` feature map of an `n`-pixel side: 3 × 3 convolutions of stride 2
    and padding 1, one per halving (MobileNetV3's stem and its strided blocks)."""
    if stride < 1 or stride & (stride - 1):
        raise ValueError(f"stride {stride}: expected a power of two")
    while stride > 1:
        n = (n - 1) // 2 + 1
        stride //= 2
    return n


def cell_shares(labels: np.ndarray, h: int, w: int, classes: int) -> np.ndarray:
    """Each class's share of the labelled pixels of each of h × w cells, (classes, h, w).

    Cell (i, j) covers rows [round(i H / h), round((i + 1) H / h)) and the same in columns, the
    pixels that `align_corners=False` upsampling puts nearest to that cell's centre."""
    big_h, big_w = labels.shape
    rows = np.round(np.arange(h + 1) * big_h / h).astype(np.int64)
    cols = np.round(np.arange(w + 1) * big_w / w).astype(np.int64)
    out = np.zeros((classes, h, w), np.float64)
    for c in range(classes):
        mask = (labels == c).astype(np.float64)
        integral = np.zeros((big_h + 1, big_w + 1))
        integral[1:, 1:] = mask.cumsum(0).cumsum(1)
        out[c] = (integral[rows[1:]][:, cols[1:]] - integral[rows[:-1]][:, cols[1:]]
                  - integral[rows[1:]][:, cols[:-1]] + integral[rows[:-1]][:, cols[:-1]])
    total = out.sum(0, keepdims=True)
    return np.divide(out, total, out=np.zeros_like(out), where=total > 0)


def upsample_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of PyTorch's bilinear interpolation with `align_corners=False`."""
    src = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    src = np.clip(src, 0.0, None)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    lam = src - i0
    m = np.zeros((n_out, n_in))
    m[np.arange(n_out), i0] += 1.0 - lam
    m[np.arange(n_out), i1] += lam
    return m


def reference_labels(labels: np.ndarray, stride: int, classes: int) -> np.ndarray:
    big_h, big_w = labels.shape
    h, w = feature_size(big_h, stride), feature_size(big_w, stride)
    shares = cell_shares(labels, h, w, classes)
    up_r, up_c = upsample_matrix(h, big_h), upsample_matrix(w, big_w)
    scores = np.einsum("Hh,chw,Ww->cHW", up_r, shares, up_c, optimize=True)
    return scores.argmax(0).astype(np.uint8)


def erode(mask: np.ndarray, r: int) -> np.ndarray:
    """Binary erosion by a (2r + 1)² square; pixels outside the image count as set."""
    out = mask.copy()
    for axis in (0, 1):
        acc = out.copy()
        for d in range(1, r + 1):
            fwd = np.ones_like(out)
            bwd = np.ones_like(out)
            if axis == 0:
                fwd[:-d] = out[d:]
                bwd[d:] = out[:-d]
            else:
                fwd[:, :-d] = out[:, d:]
                bwd[:, d:] = out[:, :-d]
            acc &= fwd & bwd
        out = acc
    return out


def confusion(truth: np.ndarray, pred: np.ndarray, classes: int) -> np.ndarray:
    valid = truth != IGNORE
    if pred.shape != truth.shape:
        raise ValueError(f"prediction {pred.shape} against labels {truth.shape}")
    if (pred[valid] >= classes).any():
        raise ValueError(f"prediction holds class {int(pred[valid].max())} of {classes}")
    idx = truth[valid].astype(np.int64) * classes + pred[valid].astype(np.int64)
    return np.bincount(idx, minlength=classes * classes).reshape(classes, classes)


def iou(conf: np.ndarray) -> np.ndarray:
    tp = np.diag(conf).astype(np.float64)
    denom = conf.sum(0) + conf.sum(1) - tp
    return np.divide(tp, denom, out=np.full_like(tp, np.nan), where=denom > 0) * 100.0


def read_labels(path: Path) -> np.ndarray:
    img = Image.open(path)
    if img.mode not in ("L", "P"):
        raise ValueError(f"{path}: label map of mode {img.mode}, expected 8-bit gray")
    return np.asarray(img, dtype=np.uint8)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="an export of `semshare sim export`")
    ap.add_argument("--camera", choices=("60", "120"), default="60")
    ap.add_argument("--limit", type=int, default=None, help="only the first N pairs")
    ap.add_argument("--strides", default="4,8,16", help="output strides of the resolution reference")
    ap.add_argument("--pred", type=Path, default=None, help="a folder of predicted NNNN_<camera>.png label maps")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    args = ap.parse_args(argv)

    strides = [int(s) for s in args.strides.split(",")]
    for s in strides:
        feature_size(8, s)  # validates
    files = sorted(args.data.glob(f"*_{args.camera}_labels.png"))
    if not files:
        print(f"error: {args.data}: no *_{args.camera}_labels.png", file=sys.stderr)
        return 2
    if args.limit is not None:
        files = files[: args.limit]
    k = len(CLASSES)
    conf_ref = {s: np.zeros((k, k), np.int64) for s in strides}
    conf_pred = np.zeros((k, k), np.int64)
    radii = (1, 2, 4)
    survive = np.zeros((len(radii), k), np.int64)
    pixels = np.zeros(k, np.int64)
    for n, path in enumerate(files):
        truth = read_labels(path)
        for c in range(k):
            mask = truth == c
            pixels[c] += mask.sum()
            for i, r in enumerate(radii):
                survive[i, c] += erode(mask, r).sum()
        masked = np.where(truth == IGNORE, 0, truth)
        for s in strides:
            conf_ref[s] += confusion(truth, reference_labels(masked, s, k), k)
        if args.pred is not None:
            stem = path.name[: -len("_labels.png")]
            conf_pred += confusion(truth, read_labels(args.pred / f"{stem}.png"), k)
        print(f"\r{n + 1}/{len(files)} label maps", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)

    share = pixels / pixels.sum() * 100.0
    head = ["class", "pixels %"] + [f"stride {s} IoU" for s in strides] + [f"left after r={r} %" for r in radii]
    rows = []
    for c in range(k):
        cells = [CLASSES[c], f"{share[c]:.3f}"] + [f"{iou(conf_ref[s])[c]:.1f}" for s in strides]
        cells += [f"{survive[i, c] / max(pixels[c], 1) * 100:.0f}" for i in range(len(radii))]
        rows.append(cells)
    mean = ["**mIoU**", ""] + [f"**{np.nanmean(iou(conf_ref[s])):.1f}**" for s in strides] + [""] * len(radii)
    print(f"CAM-{args.camera}, {len(files)} label maps of {args.data}: the resolution reference")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for cells in rows + [mean]:
        print("| " + " | ".join(cells) + " |")
    out = {"camera": args.camera, "maps": len(files), "classes": list(CLASSES), "pixel_share": share.tolist(),
           "reference_iou": {str(s): iou(conf_ref[s]).tolist() for s in strides},
           "survive_erosion": {str(r): (survive[i] / np.maximum(pixels, 1)).tolist() for i, r in enumerate(radii)}}
    if args.pred is not None:
        model_iou = iou(conf_pred)
        recall = np.diag(conf_pred) / np.maximum(conf_pred.sum(1), 1) * 100.0
        precision = np.diag(conf_pred) / np.maximum(conf_pred.sum(0), 1) * 100.0
        print(f"\nthe predictions of {args.pred}: mIoU {np.nanmean(model_iou):.1f}")
        print("| class | IoU | recall | precision | its missed pixels predicted as |")
        print("|---|---:|---:|---:|---|")
        for c in range(k):
            missed = conf_pred[c].astype(np.float64).copy()
            missed[c] = 0
            total = missed.sum()
            where = ", ".join(f"{CLASSES[j]} {missed[j] / total * 100:.0f} %"
                              for j in np.argsort(-missed) if total > 0 and missed[j] / total >= 0.05)
            print(f"| {CLASSES[c]} | {model_iou[c]:.1f} | {recall[c]:.1f} | {precision[c]:.1f} | {where} |")
        out.update(model_iou=model_iou.tolist(), recall=recall.tolist(), precision=precision.tolist(),
                   confusion=conf_pred.tolist())
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
