"""A picture of label maps side by side: for each pair of an export, the camera image, its ground
truth and each model's labels (`semshared infer --model dual --labels-out DIR/<stem>`), one column
per pair, cropped to the rows that hold the rare classes; the engine's palette.

    python -m semshare_train.compare_figure --data /work/train-data/test960 --pairs 0199 0176 \\
        --labels "default before offsets=/tmp/fig/old" --labels "default after offsets=/tmp/fig/new" \\
        --out ../models/calibration_cam60.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from .ceiling import IGNORE, read_labels

#: `service/src/image.rs`'s PALETTE: background, road, person, car, barrier, cycle.
PALETTE = np.array([[0, 0, 0], [128, 64, 128], [220, 20, 60], [0, 0, 142], [153, 153, 153], [119, 11, 32]], np.uint8)
RARE = (2, 4, 5)


def titled(rgb: np.ndarray, title: str) -> np.ndarray:
    im = Image.fromarray(np.ascontiguousarray(rgb))
    draw = ImageDraw.Draw(im)
    draw.rectangle([0, 0, 8 + 7 * len(title), 16], fill=(255, 255, 255))
    draw.text((4, 3), title, fill=(0, 0, 0))
    return np.asarray(im)


def coloured(labels: np.ndarray) -> np.ndarray:
    valid = labels != IGNORE
    if (labels[valid] >= len(PALETTE)).any():
        raise ValueError(f"label {int(labels[valid].max())} outside the palette's {len(PALETTE)} classes")
    return PALETTE[np.where(valid, labels, 0)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="an export of `semshare sim export`")
    ap.add_argument("--pairs", nargs="+", required=True, help="the stems of the pairs, e.g. 0199")
    ap.add_argument("--camera", choices=("60", "120"), default="60")
    ap.add_argument("--labels", action="append", required=True, metavar="TITLE=DIR",
                    help="a model's label maps: DIR/<stem>/labels<camera>.png (repeatable, in order)")
    ap.add_argument("--rows", type=int, default=280, help="the height of each crop")
    ap.add_argument("--scale", type=float, default=0.75, help="the picture's scale")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    try:
        models = [entry.split("=", 1) for entry in args.labels]
        if any(len(m) != 2 for m in models):
            raise ValueError(f"--labels {args.labels}: expected TITLE=DIR")
        columns = []
        for stem in args.pairs:
            truth = read_labels(args.data / f"{stem}_{args.camera}_labels.png")
            image = np.asarray(Image.open(args.data / f"{stem}_{args.camera}.png").convert("RGB"))
            rows = np.where(np.isin(truth, RARE).any(axis=1))[0]
            first = int(rows.min()) - 20 if len(rows) else 0
            top = max(0, min(first, truth.shape[0] - args.rows))
            crop = slice(top, top + args.rows)
            panels = [titled(image[crop], f"CAM-{args.camera} image"), titled(coloured(truth)[crop], "ground truth")]
            for title, folder in models:
                labels = read_labels(Path(folder) / stem / f"labels{args.camera}.png")
                if labels.shape != truth.shape:
                    raise ValueError(f"{folder}/{stem}: labels {labels.shape} against the export's {truth.shape}")
                panels.append(titled(coloured(labels)[crop], title))
            columns.append(np.concatenate(panels, axis=0))
            columns.append(np.full((columns[-1].shape[0], 8, 3), 255, np.uint8))
        picture = Image.fromarray(np.concatenate(columns[:-1], axis=1))
        size = (round(picture.width * args.scale), round(picture.height * args.scale))
        picture = picture.resize(size, Image.LANCZOS).quantize(colors=128, method=Image.Quantize.MEDIANCUT)
        picture.save(args.out, optimize=True)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({size[0]}×{size[1]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
