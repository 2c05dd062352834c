"""The flow stage's losses: zero for the exact flow where they should be, and the warps agree
with Data_Sim's convention."""

import math
import unittest

import torch

from semshare_train import datasim, flow_train


def smooth_image(h: int, w: int, seed: int) -> torch.Tensor:
    noise = torch.rand(1, 3, h + 4, w + 4, generator=torch.Generator().manual_seed(seed))
    return torch.nn.functional.avg_pool2d(noise, 5, stride=1)[0]


class FlowLossTest(unittest.TestCase):
    def test_backward_warp_matches_datasim(self):
        img = smooth_image(64, 128, 0)
        t = datasim.Perturbation(0.97, math.radians(3.0), -5.0, 6.0).matrix(64.0, 32.0)
        img2, flow, valid = datasim.make_pair(img, t)
        ours, inside = flow_train.backward_warp(img2[None], flow[None])
        ref = datasim.warp_back(img2, flow)
        self.assertTrue(torch.equal(inside[0], valid))
        x, y = datasim.pixel_grid(64, 128)
        tx, ty = x + flow[0], y + flow[1]
        m = (tx >= 0) & (tx <= 127) & (ty >= 0) & (ty <= 63)  # away from the padding, where they differ
        torch.testing.assert_close(ours[0][:, m], ref[:, m].float(), rtol=1e-4, atol=1e-4)

    def test_multiscale_gt_is_a_masked_average(self):
        flow = torch.arange(2 * 8 * 8, dtype=torch.float32).view(1, 2, 8, 8)
        valid = torch.ones(1, 8, 8, dtype=torch.bool)
        valid[0, :2, :2] = False
        gt, ok = flow_train.multiscale_gt(flow, valid, 1)
        self.assertEqual(tuple(gt.shape), (1, 2, 4, 4))
        self.assertFalse(bool(ok[0, 0, 0]))
        self.assertAlmostEqual(float(gt[0, 0, 1, 1]), float(flow[0, 0, 2:4, 2:4].mean()) / 20, places=5)

    def test_unsupervised_terms_prefer_the_true_flow(self):
        img = smooth_image(64, 128, 1)
        t = datasim.Perturbation(1.03, math.radians(-4.0), 8.0, -3.0).matrix(64.0, 32.0)
        img2, flow, _ = datasim.make_pair(img, t)
        costs = {}
        for name, f in (("true", flow[None]), ("zero", torch.zeros_like(flow)[None])):
            warped, inside = flow_train.backward_warp(img2[None].float(), f)
            m = inside[:, None].float()
            costs[name] = float(((warped - img[None]).abs() * m).sum() / m.sum())
            costs[name + "_ssim"] = float((flow_train.ssim_map(warped, img[None]) * m).sum() / m.sum())
        self.assertLess(costs["true"], 0.2 * costs["zero"])
        self.assertLess(costs["true_ssim"], costs["zero_ssim"])
        self.assertEqual(float(flow_train.smoothness(torch.zeros(1, 2, 8, 8), torch.rand(1, 3, 8, 8))), 0.0)

    def test_supervised_loss_runs_and_backpropagates(self):
        model = flow_train.build_pwc("lite")
        batch = {"img1": torch.rand(2, 3, 64, 128), "img2": torch.rand(2, 3, 64, 128),
                 "flow": torch.randn(2, 2, 64, 128), "flow_valid": torch.rand(2, 64, 128) > 0.2}
        loss = flow_train.supervised_loss(model, batch)
        loss.backward()
        self.assertTrue(torch.isfinite(loss))
        self.assertIsNotNone(model.predict_flow6.weight.grad)


if __name__ == "__main__":
    unittest.main()
