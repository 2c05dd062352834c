"""The training code against the references: the batched dual forward pass against
`dual.DualLoosely`, the IoU against a NumPy confusion matrix, and (when the `semshare` binary is
found: $SEMSHARE or target/release/semshare) the data loader, a short run with kill + resume,
and the export."""

import contextlib
import io
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np
import torch

from semshare_train import data, dual, sharing, train
from semshare_train.ffm import FFM_TYPES, build_ffm, ffm_mid
from semshare_train.fixtures import IMAGENET_MEAN, IMAGENET_STD, build_model

REPO = Path(__file__).resolve().parents[2]
SEMSHARE = os.environ.get("SEMSHARE", str(REPO / "target/release/semshare"))
HAVE_SEMSHARE = Path(SEMSHARE).exists() or shutil.which(SEMSHARE) is not None


def randomise_bn(model: torch.nn.Module, gen: torch.Generator) -> None:
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(0.1 * torch.randn(m.num_features, generator=gen))
            m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=gen))


def unnormalize(x: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return x * std + mean


class DualForwardTest(unittest.TestCase):
    @torch.no_grad()
    def test_batched_forward_matches_the_reference(self):
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(1)
        size120, size60 = (96, 64), (80, 56)
        h = sharing.homography_120_to_60(size120, size60)
        for kind in FFM_TYPES:
            model = dual.DualLoosely(build_model(), build_ffm(kind, 40, 6, 16), build_ffm(kind, 6, 6, 16)).eval()
            randomise_bn(model, gen)
            x120 = torch.randn(2, 3, size120[1], size120[0], generator=gen)
            x60 = torch.randn(2, 3, size60[1], size60[0], generator=gen)
            flow = 3 * torch.randn(2, 2, size60[1], size60[0], generator=gen)
            for mode in ("none", "gt"):
                batch = {"img120": x120, "img60": x60, "h": torch.from_numpy(h)[None].repeat(2, 1, 1)}
                if mode == "gt":
                    batch["flow"] = flow
                out = train.dual_forward(model, train.SharingMaps(mode), batch, frozen_seg=True, detach60=False)
                for i in range(2):
                    # The reference takes RGB in [0, 1] and normalises it itself; the batches hold
                    # normalised images.
                    ref = model(unnormalize(x120[i:i + 1]), unnormalize(x60[i:i + 1]), h,
                                flow[i:i + 1] if mode == "gt" else None)
                    for key in ("logits120", "logits60", "seg_logits120"):
                        torch.testing.assert_close(out[key][i:i + 1], ref[key], rtol=1e-5, atol=1e-5,
                                                   msg=f"{kind}/{mode}/{key}")
                    self.assertTrue(torch.equal(out["overlap120"][i, 0] > 0, ref["overlap120"] > 0))


class TightForwardTest(unittest.TestCase):
    @torch.no_grad()
    def test_batched_tightly_forward_matches_the_reference(self):
        from semshare_train.ffm_fixtures import randomise
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(2)
        size120, size60 = (128, 80), (112, 72)
        h = sharing.homography_120_to_60(size120, size60)
        light, tight = dual.LightPyramid(), dual.TightFlow()
        randomise(light, gen)
        randomise(tight, gen)
        for m in (light, tight):  # small weights: a flow of a few pixels, not a hundred
            for prm in m.parameters():
                prm.mul_(0.3)
        model = dual.DualTightly(build_model(), light, tight, build_ffm("residual", 40, 6, 16),
                                 build_ffm("residual", 6, 6, 16)).eval()
        randomise_bn(model, gen)
        x120 = torch.randn(2, 3, size120[1], size120[0], generator=gen)
        x60 = torch.randn(2, 3, size60[1], size60[0], generator=gen)
        batch = {"img120": x120, "img60": x60, "h": torch.from_numpy(h)[None].repeat(2, 1, 1)}
        out = train.dual_forward(model, train.SharingMaps("model"), batch, frozen_seg=True, detach60=False)
        self.assertGreater(float(out["flow"].abs().max()), 0.1)  # the decoders are not a no-op
        for i in range(2):
            ref = model(unnormalize(x120[i:i + 1]), unnormalize(x60[i:i + 1]), h)
            for key in ("logits120", "logits60", "seg_logits120", "flow"):
                torch.testing.assert_close(out[key][i:i + 1], ref[key], rtol=1e-4, atol=1e-4, msg=key)
            self.assertTrue(torch.equal(out["overlap120"][i, 0] > 0, ref["overlap120"] > 0))

    def test_multiscale_ground_truth_covers_odd_sizes(self):
        from semshare_train import flow_train
        flow = torch.arange(2 * 6 * 10, dtype=torch.float32).view(1, 2, 6, 10)
        valid = torch.ones(1, 6, 10, dtype=torch.bool)
        gt, ok = flow_train.multiscale_gt(flow, valid, 2, (2, 3))  # stride-2 convs: ceil(6/4), ceil(10/4)
        self.assertEqual(tuple(gt.shape), (1, 2, 2, 3))
        # blocks that are half padding are not valid (the > 0.5 rule): the last row and column
        self.assertEqual(ok[0].tolist(), [[True, True, False], [False, False, False]])
        # the first block is the mean of the 4×4 top-left pixels, in units of 20 px
        torch.testing.assert_close(gt[0, 0, 0, 0], flow[0, 0, :4, :4].mean() / 20)
        # the last column's blocks average only the 2 real columns
        torch.testing.assert_close(gt[0, 0, 0, 2], flow[0, 0, :4, 8:].mean() / 20)
        with self.assertRaises(ValueError):
            flow_train.multiscale_gt(flow, valid, 2, (1, 3))

    def test_full_resolution_flow_scales_per_axis(self):
        flow = torch.zeros(1, 2, 3, 4)
        flow[:, 0], flow[:, 1] = 1.0, -2.0  # one grid pixel right, two up
        full = train.full_resolution_flow(flow, (12, 20))
        torch.testing.assert_close(full[:, 0], torch.full((1, 12, 20), 5.0))
        torch.testing.assert_close(full[:, 1], torch.full((1, 12, 20), -8.0))


class FfmMidTest(unittest.TestCase):
    """`ffm_mid` reads the hidden channels of every FFM kind back from its state dict (the
    exporter relies on it to rebuild a model file's FFMs)."""

    def test_each_kind_round_trips_its_mid(self):
        for kind in FFM_TYPES:
            for mid in (8, 24):
                sd = {f"ffm60.{k}": v for k, v in build_ffm(kind, 40, 6, mid).state_dict().items()}
                expected = 0 if kind == "basic" else mid
                self.assertEqual(ffm_mid(kind, sd, "ffm60."), expected, kind)

    def test_unknown_kinds_and_missing_tensors_are_errors(self):
        with self.assertRaisesRegex(ValueError, "unknown FFM type"):
            ffm_mid("fancy", {})
        with self.assertRaisesRegex(ValueError, "ffm120.expand.0.weight"):
            ffm_mid("bottleneck", {}, "ffm120.")


class IouTest(unittest.TestCase):
    def test_against_a_numpy_confusion_matrix(self):
        rng = np.random.default_rng(0)
        target = rng.integers(0, 6, size=(3, 40, 50))
        target[0, :5] = data.IGNORE_INDEX
        pred = np.where(rng.random(target.shape) < 0.6, target, rng.integers(0, 6, size=target.shape)) % 6
        pred[target == 4] = 1  # class 4 is never predicted: IoU 0
        keep = target != data.IGNORE_INDEX
        conf = np.zeros((6, 6), np.int64)
        np.add.at(conf, (target[keep], pred[keep]), 1)
        iou = np.diag(conf) / (conf.sum(0) + conf.sum(1) - np.diag(conf))
        rep = train.iou_report(train.confusion(torch.from_numpy(pred), torch.from_numpy(target)))
        got = np.array([rep["iou"][c] for c in data.CLASSES])
        np.testing.assert_allclose(got, np.round(iou * 100, 2))
        self.assertAlmostEqual(rep["miou"], round(iou.mean() * 100, 2))
        self.assertEqual(rep["iou"]["barrier"], 0.0)

    def test_absent_class_is_left_out_of_the_mean(self):
        target = torch.tensor([[0, 0, 1, 1]])
        rep = train.iou_report(train.confusion(target.clone(), target))
        self.assertIsNone(rep["iou"]["person"])
        self.assertEqual(rep["miou"], 100.0)


class RecipeTest(unittest.TestCase):
    """The class-balancing parts of the recipe: crops around rare classes, the sqrt weights, OHEM."""

    def test_full_window_crop_is_the_image(self):
        lab = np.arange(12 * 20).reshape(12, 20)
        np.testing.assert_array_equal(data.crop_nearest(lab, (0, 0, 20, 12), (20, 12)), lab)
        # a window of half the size at scale 1 is the sub-array
        np.testing.assert_array_equal(data.crop_nearest(lab, (4, 2, 14, 8), (10, 6)), lab[2:8, 4:14])

    def test_rare_crops_hold_the_rare_class_and_stay_inside(self):
        lab = np.zeros((60, 100), np.uint8)
        lab[50:53, 90:93] = 5  # a cycle in a corner
        rng = np.random.default_rng(0)
        for _ in range(50):
            box = data.crop_box(lab, (20, 12), 1.0, rng, rare_crop=1.0)
            x0, y0, x1, y1 = box
            self.assertTrue(0 <= x0 and x1 <= 100 and 0 <= y0 and y1 <= 60, box)
            self.assertAlmostEqual(x1 - x0, 20)
            self.assertIn(5, data.crop_nearest(lab, box, (20, 12)))
        # without the rare class, or with rare_crop 0, the window is placed uniformly
        hits = sum(5 in data.crop_nearest(lab, data.crop_box(lab, (20, 12), 1.0, rng, 0.0), (20, 12))
                   for _ in range(200))
        self.assertLess(hits, 40)

    def test_a_scale_too_small_to_fill_the_crop_is_raised(self):
        lab = np.zeros((60, 100), np.uint8)
        box = data.crop_box(lab, (50, 30), 0.1, np.random.default_rng(1), 0.0)
        self.assertEqual(box, (0.0, 0.0, 100.0, 60.0))

    def test_sqrt_weights_average_one_per_pixel_and_are_capped(self):
        freq = np.array([0.6, 0.3, 0.02, 0.07, 0.006, 0.004])
        w = train.sqrt_weights(freq, cap=5.0)
        self.assertTrue((w <= 5.0).all() and (w >= 0.2).all())
        self.assertLess(w[0], w[1])
        self.assertLess(w[1], w[3])
        unclipped = train.sqrt_weights(freq, cap=1e9)
        self.assertAlmostEqual(float((freq * unclipped).sum()), 1.0, places=9)
        np.testing.assert_allclose(unclipped[2] / unclipped[0], np.sqrt(0.6 / 0.02))
        self.assertEqual(train.sqrt_weights(np.array([0.5, 0.5, 0.0]), cap=5.0)[2], 5.0)

    def test_loss60_weight_is_the_finetune_stages(self):
        base = ["--data", "d", "--run", "r"]
        self.assertEqual(train.parse_args(["finetune", *base]).loss60_weight, 1.0)
        self.assertEqual(train.parse_args(["finetune", *base, "--loss60-weight", "2"]).loss60_weight, 2.0)
        for argv in (["ffm", *base, "--loss60-weight", "2"], ["finetune", *base, "--loss60-weight", "0"]):
            with self.assertRaises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
                train.parse_args(argv)

    def test_ohem_is_the_mean_of_the_hardest_pixels(self):
        gen = torch.Generator().manual_seed(0)
        logits = torch.randn(2, 6, 80, 64, generator=gen)
        target = torch.randint(0, 6, (2, 80, 64), generator=gen)
        target[0, :5] = data.IGNORE_INDEX
        args = type("A", (), {"ohem": 0.0, "ce_weights": None})()
        plain = train.segmentation_loss(logits, target, args)
        torch.testing.assert_close(plain, torch.nn.functional.cross_entropy(logits, target, ignore_index=255))
        args.ohem = 0.5
        per = torch.nn.functional.cross_entropy(logits, target, ignore_index=255, reduction="none")
        per = per[target != 255]
        k = max(int(per.numel() * 0.5), train.OHEM_MIN_KEPT)
        torch.testing.assert_close(train.segmentation_loss(logits, target, args),
                                   per.sort(descending=True).values[:k].mean())
        self.assertGreater(train.segmentation_loss(logits, target, args), plain)


@unittest.skipUnless(HAVE_SEMSHARE, f"needs the semshare binary ({SEMSHARE}; set $SEMSHARE)")
class ExportedDataTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = Path(tempfile.mkdtemp(prefix="semshare-train-test-"))
        cls.root = cls.tmp / "sim"
        subprocess.run([SEMSHARE, "sim", "export", "--pairs", "6", "--seed", "3", "--size", "128x80",
                        "--out", str(cls.root)], check=True, capture_output=True)

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.tmp, ignore_errors=True)

    def test_split_is_by_scene_and_disjoint(self):
        ex = data.SimExport(self.root)
        tr, va = ex.split("train", 0.34), ex.split("val", 0.34)
        self.assertEqual(len(tr) + len(va), 6)
        self.assertFalse({s.scene for s in tr} & {s.scene for s in va})

    def test_gt_flow_explains_cam60_from_cam120(self):
        ex = data.SimExport(self.root)
        ds = data.PairDataset(ex, "all")
        for i in range(len(ds)):
            item = ds[i]
            img120 = data.denormalise(item["img120"])[None].double()
            img60 = data.denormalise(item["img60"]).double()
            valid = item["flow_valid"]
            h = item["h"].numpy()
            errs = {}
            for name, flow in (("gt", item["flow"][None]), ("none", None)):
                coords, ok = sharing.map_60_to_120(h, ex.size120, ex.size60, flow, tuple(img60.shape[1:]),
                                                   tuple(img120.shape[2:]))
                warped = sharing.sample_border(img120, coords[..., 0], coords[..., 1])[0]
                m = valid & ok
                errs[name] = float((warped - img60).abs()[:, m].mean())
            # the exact flow explains CAM-60 better than the homography alone (parallax)
            self.assertLess(errs["gt"], errs["none"] + 1e-9, errs)
            self.assertLess(errs["gt"], 0.08, errs)

    def test_seg_crops_have_the_crop_size_and_labels_of_the_image(self):
        ex = data.SimExport(self.root)
        ds = data.SegDataset(ex, "all", augment=True, crop=(64, 40), scales=(0.5, 1.0), rare_crop=0.5)
        for i in range(len(ds)):
            x, y = ds[i]
            self.assertEqual(tuple(x.shape), (3, 40, 64))
            self.assertEqual(tuple(y.shape), (40, 64))
            self.assertTrue(set(y.unique().tolist()) <= set(range(len(data.CLASSES))) | {data.IGNORE_INDEX})
        x0, y0 = ds[0]
        ds.epoch = 0
        x1, y1 = ds[0]  # the same seed, epoch and index: the same crop
        torch.testing.assert_close(x0, x1)
        self.assertTrue(torch.equal(y0, y1))

    def test_resize_keeps_the_homography_consistent(self):
        ex = data.SimExport(self.root)
        full = data.PairDataset(ex, "all")[0]
        half = data.PairDataset(ex, "all", size120=(64, 40), size60=(64, 40))[0]
        s120 = data.scale_matrix(ex.size120, (64, 40))
        s60 = data.scale_matrix(ex.size60, (64, 40))
        np.testing.assert_allclose(half["h"].numpy(), s60 @ full["h"].numpy() @ np.linalg.inv(s120))
        self.assertEqual(tuple(half["flow"].shape), (2, 40, 64))
        # H = K60 · R(120←60)ᵀ · K120⁻¹ with the rescaled intrinsics, at both sizes
        r = sharing.rotation_60_in_120(tuple(ex.manifest["rig"]["euler_xyz_rad"]))
        for item in (full, half):
            h = item["k60"].numpy() @ r.T @ np.linalg.inv(item["k120"].numpy())
            np.testing.assert_allclose(h / h[2, 2], item["h"].numpy() / item["h"].numpy()[2, 2], rtol=1e-6, atol=1e-6)
        self.assertEqual(tuple(half["lab60"].shape), (40, 64))
        # flow values scale with the image: nearest-centre sample of the full-res flow, halved
        idx_y, idx_x = data.nearest_index(40, 80), data.nearest_index(64, 128)
        np.testing.assert_allclose(half["flow"].numpy(), full["flow"].numpy()[:, idx_y][:, :, idx_x] * 0.5,
                                   rtol=1e-6, atol=1e-5)

    def test_tightly_coupled_stages_train_and_export(self):
        cwd = Path(__file__).resolve().parents[1]
        common = ["--data", str(self.root), "--batch", "2", "--val-fraction", "0.34", "--ckpt-every", "100"]
        runs = self.tmp / "tightly"

        def stage(*args: str) -> str:
            return subprocess.run([sys.executable, "-m", "semshare_train.train", *args, *common], cwd=cwd,
                                  check=True, capture_output=True, text=True).stdout

        stage("seg", "--run", str(runs / "seg"), "--steps", "2")
        log = stage("tight", "--run", str(runs / "tight"), "--init", str(runs / "seg"), "--steps", "4")
        self.assertIn("aepe_zero_flow", log)
        tight = torch.load(runs / "tight" / "last.pt", weights_only=False)
        seg = torch.load(runs / "seg" / "last.pt", weights_only=False)
        self.assertEqual(tight["config"]["mode"], "tightly")
        for k, v in seg["model"].items():  # the segmentation network stays frozen
            torch.testing.assert_close(tight["model"][f"seg.{k}"], v, rtol=0, atol=0, msg=k)
        self.assertGreater(float(tight["model"]["flow.predict_flow2.weight"].abs().max()), 0)
        stage("ffm", "--run", str(runs / "ffm"), "--init", str(runs / "tight"), "--steps", "2",
              "--ffm60", "basic", "--ffm120", "basic")
        ffm = torch.load(runs / "ffm" / "last.pt", weights_only=False)
        self.assertEqual((ffm["config"]["mode"], ffm["config"]["flow"]), ("tightly", "model"))
        for k, v in tight["model"].items():  # seg, light and flow frozen in the ffm stage
            torch.testing.assert_close(ffm["model"][k], v, rtol=0, atol=0, msg=k)
        out = self.tmp / "tightly.safetensors"
        subprocess.run([sys.executable, "-m", "semshare_train.export", str(runs / "ffm"), "--dual-out", str(out)],
                       cwd=cwd, check=True, capture_output=True)
        from safetensors import safe_open
        got = safe_open(str(out), "pt")
        self.assertEqual(got.metadata()["semshare.mode"], "tightly")
        self.assertEqual(got.metadata()["semshare.flow"], "tight")
        self.assertEqual({k.split(".")[0] for k in got.keys()}, {"seg", "light", "flow", "ffm60", "ffm120"})
        refused = subprocess.run([sys.executable, "-m", "semshare_train.export", str(runs / "tight"), "--dual-out",
                                  str(self.tmp / "x.safetensors")], cwd=cwd, capture_output=True, text=True)
        self.assertNotEqual(refused.returncode, 0)
        self.assertIn("no fusion modules", refused.stderr)
        # the exported file starts the fine-tune stage in place of its run: the file's values, in f32
        stage("finetune", "--run", str(runs / "ft"), "--init", str(out), "--steps", "1",
              "--ffm60", "basic", "--ffm120", "basic", "--loss60-weight", "2")
        ft = torch.load(runs / "ft" / "last.pt", weights_only=False)
        self.assertEqual((ft["config"]["mode"], ft["config"]["flow"]), ("tightly", "model"))
        for k in got.keys():
            if k.startswith(("light.", "flow.")):  # not trained by finetune
                torch.testing.assert_close(ft["model"][k], got.get_tensor(k).float(), rtol=0, atol=0, msg=k)
        seg_file = self.tmp / "seg-only.safetensors"
        subprocess.run([sys.executable, "-m", "semshare_train.export", str(runs / "seg"), "--seg-out", str(seg_file)],
                       cwd=cwd, check=True, capture_output=True)
        refused = subprocess.run([sys.executable, "-m", "semshare_train.train", "finetune", "--run",
                                  str(runs / "ft2"), "--init", str(seg_file), "--steps", "1", *common],
                                 cwd=cwd, capture_output=True, text=True)
        self.assertNotEqual(refused.returncode, 0)
        self.assertIn("not an exported dual file", refused.stderr)

    def test_loosely_coupled_pwc_stage_trains_and_exports(self):
        cwd = Path(__file__).resolve().parents[1]
        common = ["--data", str(self.root), "--batch", "2", "--val-fraction", "0.34", "--ckpt-every", "100"]
        runs = self.tmp / "pwc"

        def stage(*args: str) -> None:
            subprocess.run([sys.executable, "-m", "semshare_train.train", *args, *common], cwd=cwd, check=True,
                           capture_output=True)

        stage("seg", "--run", str(runs / "seg"), "--steps", "2")
        stage("flow", "--run", str(runs / "flow"), "--steps", "2", "--crop", "128x64")
        stage("ffm", "--run", str(runs / "ffm"), "--init", str(runs / "seg"), "--flow-run", str(runs / "flow"),
              "--flow-scale", "1.0", "--steps", "2")
        flow = torch.load(runs / "flow" / "last.pt", weights_only=False)["model"]
        ffm = torch.load(runs / "ffm" / "last.pt", weights_only=False)
        self.assertEqual((ffm["config"]["flow"], ffm["config"]["flow_pwc"]), ("model", "lite"))
        # the dual model feeds the PWC-Net RGB, the flow stage trained it on BGR: same function
        from semshare_train import flow_train
        bgr, rgb = flow_train.build_pwc("lite").eval(), flow_train.build_pwc("lite").eval()
        bgr.load_state_dict(flow)
        rgb.load_state_dict({k[len("flow."):]: v for k, v in ffm["model"].items() if k.startswith("flow.")})
        a, b = torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128)
        with torch.no_grad():
            torch.testing.assert_close(rgb(a, b), bgr(a.flip(1), b.flip(1)), rtol=1e-4, atol=1e-5)
        out = self.tmp / "loosely_pwc.safetensors"
        subprocess.run([sys.executable, "-m", "semshare_train.export", str(runs / "ffm"), "--dual-out", str(out),
                        "--flow-scale", "0.5"], cwd=cwd, check=True, capture_output=True)
        from safetensors import safe_open
        got = safe_open(str(out), "pt")
        self.assertEqual({k: got.metadata()[k] for k in ("semshare.mode", "semshare.flow", "semshare.flow_scale")},
                         {"semshare.mode": "loosely", "semshare.flow": "pwc", "semshare.flow_scale": "0.5"})
        self.assertEqual({k.split(".")[0] for k in got.keys()}, {"seg", "flow", "ffm60", "ffm120"})
        # the exported file's PWC-Net onto another segmentation run (a shipped flow network on a
        # retrained network): the same f16-rounded tensors, already in RGB order
        stage("ffm", "--run", str(runs / "ffm_file"), "--init", str(runs / "seg"), "--flow-run", str(out),
              "--flow-scale", "0.5", "--steps", "2")
        again = torch.load(runs / "ffm_file" / "last.pt", weights_only=False)
        self.assertEqual((again["config"]["flow"], again["config"]["flow_pwc"]), ("model", "lite"))
        for k in got.keys():
            if k.startswith("flow."):
                torch.testing.assert_close(again["model"][k], got.get_tensor(k).float(), rtol=0, atol=0, msg=k)
        # ... and onto a model whose FFMs were trained without a flow (an ffm or finetune run): its
        # segmentation network and FFMs are the start, the file's PWC-Net is added
        stage("ffm", "--run", str(runs / "ffm_plain"), "--init", str(runs / "seg"), "--steps", "2")
        stage("ffm", "--run", str(runs / "ffm_added"), "--init", str(runs / "ffm_plain"), "--flow-run", str(out),
              "--flow-scale", "0.5", "--steps", "2", "--lr", "0")
        plain = torch.load(runs / "ffm_plain" / "last.pt", weights_only=False)["model"]
        added = torch.load(runs / "ffm_added" / "last.pt", weights_only=False)
        self.assertEqual((added["config"]["flow"], added["config"]["flow_pwc"]), ("model", "lite"))
        for k, v in plain.items():  # lr 0: no weight moves (the trained FFM's BN statistics do)
            if k.startswith("seg.") or not k.endswith(("running_mean", "running_var", "num_batches_tracked")):
                torch.testing.assert_close(added["model"][k], v, rtol=0, atol=0, msg=k)
        for k in got.keys():
            if k.startswith("flow."):
                torch.testing.assert_close(added["model"][k], got.get_tensor(k).float(), rtol=0, atol=0, msg=k)
        refused = subprocess.run([sys.executable, "-m", "semshare_train.train", "ffm", "--run", str(runs / "x"),
                                  "--init", str(runs / "seg"), "--flow-run",
                                  str(REPO / "models/loosely_bottleneck.safetensors"), *common],
                                 cwd=cwd, capture_output=True, text=True)
        self.assertNotEqual(refused.returncode, 0)
        self.assertIn("not a loosely coupled dual file with a PWC-Net", refused.stderr)

    def test_short_run_resumes_exactly_and_exports(self):
        run_dir = self.tmp / "run"
        cmd = [sys.executable, "-m", "semshare_train.train", "seg", "--data", str(self.root), "--run", str(run_dir),
               "--steps", "6", "--batch", "2", "--val-fraction", "0.34", "--log-every", "1", "--ckpt-every", "100"]
        cwd = Path(__file__).resolve().parents[1]
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in proc.stdout:
            if line.startswith("step 2/"):
                proc.send_signal(signal.SIGTERM)
        proc.stdout.close()
        self.assertEqual(proc.wait(), 128 + signal.SIGTERM)
        first = torch.load(run_dir / "last.pt", weights_only=False)["step"]
        self.assertGreaterEqual(first, 2)
        subprocess.run(cmd, cwd=cwd, check=True, capture_output=True)
        resumed = torch.load(run_dir / "last.pt", weights_only=False)
        straight = self.tmp / "straight"
        subprocess.run([c if c != str(run_dir) else str(straight) for c in cmd], cwd=cwd, check=True,
                       capture_output=True)
        once = torch.load(straight / "last.pt", weights_only=False)
        self.assertEqual(resumed["step"], 6)
        for k, v in once["model"].items():
            torch.testing.assert_close(resumed["model"][k], v, rtol=1e-5, atol=1e-6, msg=k)
        out = self.tmp / "seg.safetensors"
        subprocess.run([sys.executable, "-m", "semshare_train.export", str(run_dir), "--seg-out", str(out)],
                       cwd=cwd, check=True, capture_output=True)
        from safetensors import safe_open
        ref = safe_open(str(REPO / "service/tests/fixtures/lraspp/weights.safetensors"), "pt")
        got = safe_open(str(out), "pt")
        self.assertEqual(sorted(got.keys()), sorted(ref.keys()))
        self.assertEqual(got.metadata(), ref.metadata())
        for k in ref.keys():
            self.assertEqual(got.get_tensor(k).dtype, ref.get_tensor(k).dtype, k)
            self.assertEqual(got.get_tensor(k).shape, ref.get_tensor(k).shape, k)


if __name__ == "__main__":
    unittest.main()
