"""The training code against the references: the batched dual forward pass against
`dual.DualLoosely`, the IoU against a NumPy confusion matrix, and (when the `semshare` binary is
found: $SEMSHARE or target/release/semshare) the data loader, a short run with kill + resume,
and the export."""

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
from semshare_train.ffm import FFM_TYPES, build_ffm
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
