"""The logit-offset fit (`calibrate.py`) and the resolution reference (`ceiling.py`) against
brute force: `python -m unittest tests.test_calibrate` from `train/` (numpy, Pillow, safetensors;
torch only for the interpolation check)."""

from __future__ import annotations

import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
from PIL import Image
from safetensors.numpy import load_file, save_file

from semshare_train import calibrate, ceiling, compare_figure

K = len(ceiling.CLASSES)


def fake_split(root: Path, maps: int, rng: np.random.Generator, rare_shift: float) -> None:
    """Label maps of 32 × 48 with blobs of every class and 1/8 logits that score the true class
    highest, except that classes 4 and 5 are `rare_shift` too low (an under-predicting network)."""
    (root / "logits").mkdir()
    for n in range(maps):
        labels = np.zeros((32, 48), np.uint8)
        labels[20:, :] = 1
        for c in range(2, K):
            y, x = rng.integers(0, 28), rng.integers(0, 44)
            labels[y:y + 4, x:x + 4] = c
        labels[0, 0] = calibrate.IGNORE
        Image.fromarray(labels).save(root / f"{n:04}_60_labels.png")
        low = np.zeros((K, 4, 6), np.float32)
        cells = labels.reshape(4, 8, 6, 8).transpose(0, 2, 1, 3).reshape(4, 6, 64)
        for c in range(K):
            low[c] = (cells == c).mean(axis=2) * 4.0 + rng.normal(0, 0.3, (4, 6))
        low[4:] -= rare_shift
        save_file({"logits": low[None]}, str(root / "logits" / f"{n:04}.safetensors"))


def split_of(maps: int, seed: int, rare_shift: float, every: int = 1) -> calibrate.Split:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        fake_split(root, maps, np.random.default_rng(seed), rare_shift)
        return calibrate.Split([(root / "logits", "60")], root, None, every=every)


class LineSearch(unittest.TestCase):
    def test_every_grid_value_matches_the_brute_force_confusion(self):
        split = split_of(5, 3, 1.5)
        bias = np.array([0.0, 0.3, -0.2, 0.1, 0.7, -0.4])
        grid = np.arange(-3, 3.01, 0.25)
        for c in range(1, K):
            got = calibrate.line_search(split, bias, c, grid)
            for i, v in enumerate(grid):
                trial = bias.copy()
                trial[c] = v
                np.testing.assert_array_equal(got[i], split.confusion(trial), err_msg=f"class {c} at {v}")

    def test_the_fit_undoes_an_under_scored_class_and_never_lowers_the_miou(self):
        split = split_of(12, 5, 2.0)
        before = split.miou(np.zeros(K))
        bias, after = calibrate.fit(split)
        self.assertEqual(bias[0], 0.0)
        self.assertGreater(after, before + 5.0)
        self.assertTrue(np.all(bias[4:] > 1.0), bias)  # the two shifted classes are raised
        self.assertAlmostEqual(after, split.miou(bias))

    def test_the_pixels_left_out_are_a_subsample_of_each_map(self):
        full, half = split_of(2, 7, 0.0), split_of(2, 7, 0.0, every=2)
        self.assertEqual(len(full.truth), 2 * (32 * 48 - 1))  # the ignored pixel is not counted
        self.assertEqual(len(half.truth), 2 * (16 * 24 - 1))


class Apply(unittest.TestCase):
    def test_offsets_go_into_the_classifier_bias_or_the_dual_tensors(self):
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            offsets = root / "b.json"
            offsets.write_text(json.dumps({"bias": [0, -1, 0.5, 0, 2.5, 1]}))
            seg = root / "seg.safetensors"
            save_file({calibrate.SEG_BIAS: np.arange(K, dtype=np.float16), "w": np.ones(3, np.float16)}, str(seg))
            calibrate.apply(seg, root / "seg_cal.safetensors", None, None, offsets)
            out = load_file(str(root / "seg_cal.safetensors"))
            self.assertEqual(out[calibrate.SEG_BIAS].dtype, np.float16)
            np.testing.assert_allclose(out[calibrate.SEG_BIAS], np.arange(K) + [0, -1, 0.5, 0, 2.5, 1])
            np.testing.assert_array_equal(out["w"], np.ones(3))

            dual = root / "dual.safetensors"
            save_file({"seg.x": np.zeros(2, np.float16)}, str(dual), metadata={"semshare.mode": "loosely"})
            calibrate.apply(dual, root / "dual_cal.safetensors", offsets, None, None)
            out = load_file(str(root / "dual_cal.safetensors"))
            np.testing.assert_array_equal(out["logit_bias60"], np.array([0, -1, 0.5, 0, 2.5, 1], np.float32))
            self.assertNotIn("logit_bias120", out)
            # A calibrated file calibrated again: its logits had the first offsets, so they add up.
            calibrate.apply(root / "dual_cal.safetensors", root / "dual_cal2.safetensors", offsets, offsets, None)
            out = load_file(str(root / "dual_cal2.safetensors"))
            np.testing.assert_array_equal(out["logit_bias60"], np.array([0, -2, 1, 0, 5, 2], np.float32))
            np.testing.assert_array_equal(out["logit_bias120"], np.array([0, -1, 0.5, 0, 2.5, 1], np.float32))

            with self.assertRaisesRegex(ValueError, "dual-camera file"):
                calibrate.apply(dual, root / "x.safetensors", None, None, offsets)
            with self.assertRaisesRegex(ValueError, "segmentation file"):
                calibrate.apply(seg, root / "x.safetensors", offsets, None, None)
            offsets.write_text(json.dumps({"bias": [0, 1]}))
            with self.assertRaisesRegex(ValueError, "6 finite numbers"):
                calibrate.apply(seg, root / "x.safetensors", None, None, offsets)


class Ceiling(unittest.TestCase):
    def test_feature_sizes_are_mobilenets(self):
        self.assertEqual([ceiling.feature_size(604, s) for s in (2, 4, 8, 16)], [302, 151, 76, 38])
        self.assertEqual(ceiling.feature_size(960, 8), 120)
        with self.assertRaises(ValueError):
            ceiling.feature_size(604, 6)

    def test_upsampling_is_pytorchs_bilinear_without_aligned_corners(self):
        try:
            import torch
            import torch.nn.functional as F
        except ImportError:
            self.skipTest("no torch")
        x = np.random.default_rng(1).normal(size=(3, 7, 9))
        want = F.interpolate(torch.from_numpy(x)[None], size=(53, 70), mode="bilinear", align_corners=False)[0]
        got = np.einsum("Hh,chw,Ww->cHW", ceiling.upsample_matrix(7, 53), x, ceiling.upsample_matrix(9, 70))
        np.testing.assert_allclose(got, want.numpy(), atol=1e-12)

    def test_erosion_is_a_square_min_filter(self):
        mask = np.zeros((9, 9), bool)
        mask[2:7, 1:8] = True
        got = ceiling.erode(mask, 1)
        want = np.zeros_like(mask)
        want[3:6, 2:7] = True
        np.testing.assert_array_equal(got, want)

    def test_the_reference_of_stripes_as_wide_as_its_stride_is_exact(self):
        # Stripes across the rows: bilinear weights favour the nearer cell, so every row comes
        # back (in 2-D, three equal corners could outvote a fourth).
        rows = np.random.default_rng(2).integers(0, K, (8, 1))
        labels = np.kron(rows, np.ones((8, 96), np.int64)).astype(np.uint8)
        conf = ceiling.confusion(labels, ceiling.reference_labels(labels, 8, K), K)
        self.assertEqual(int(np.trace(conf)), labels.size)


class CompareFigure(unittest.TestCase):
    def test_one_column_per_pair_and_one_panel_per_model_in_the_engines_colours(self):
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            labels = np.zeros((40, 30), np.uint8)
            labels[10:20, 5:9] = 4
            for stem in ("0000", "0001"):
                Image.fromarray(labels).save(root / f"{stem}_60_labels.png")
                Image.fromarray(np.full((40, 30, 3), 90, np.uint8)).save(root / f"{stem}_60.png")
                (root / "m" / stem).mkdir(parents=True)
                Image.fromarray(labels).save(root / "m" / stem / "labels60.png")
            out = root / "fig.png"
            args = ["--data", str(root), "--pairs", "0000", "0001", "--labels", f"m={root / 'm'}",
                    "--rows", "20", "--scale", "1", "--out", str(out)]
            self.assertEqual(compare_figure.main(args), 0)
            picture = np.asarray(Image.open(out).convert("RGB"))
            self.assertEqual(picture.shape, (3 * 20, 2 * 30 + 8, 3))  # image, truth, model; 2 pairs
            # the crop starts 20 rows above the barrier (clamped at 0): the barrier's grey is in it
            self.assertTrue((np.abs(picture.astype(int) - [153, 153, 153]).sum(axis=2) < 12).any())
            labels[0, 0] = 9
            Image.fromarray(labels).save(root / "m" / "0000" / "labels60.png")
            self.assertEqual(compare_figure.main(args), 2)


if __name__ == "__main__":
    unittest.main()
