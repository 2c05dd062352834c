"""Data_Sim: warping image 2 back with the generated flow reproduces image 1 where valid."""

import math
import unittest

import numpy as np
import torch

from semshare_train import datasim


def erode(mask: torch.Tensor, r: int) -> torch.Tensor:
    """Pixels whose (2r+1)² neighbourhood is inside the mask (outside the image counts as outside)."""
    m = torch.nn.functional.pad(mask.float()[None, None], (r, r, r, r), value=0.0)
    return (-torch.nn.functional.max_pool2d(-m, 2 * r + 1, stride=1))[0, 0] > 0.5


class DataSimTest(unittest.TestCase):
    def test_identity_has_zero_flow(self):
        t = datasim.Perturbation(1.0, 0.0, 0.0, 0.0).matrix(40.0, 30.0)
        img = torch.rand(3, 60, 80, dtype=torch.float64)
        img2, flow, valid = datasim.make_pair(img, t)
        self.assertEqual(float(flow.abs().max()), 0.0)
        self.assertTrue(bool(valid.all()))
        self.assertLess(float((img2 - img).abs().max()), 1e-6)

    def test_warp_back_reproduces_image1_exactly_for_linear_images(self):
        # Bilinear interpolation is exact on an affine image, so any error is in the flow.
        h, w = 90, 120
        x, y = datasim.pixel_grid(h, w)
        img = torch.stack([0.01 * x + 0.02 * y, 0.5 - 0.003 * x, 0.2 + 0.007 * y])
        rng = np.random.default_rng(3)
        for _ in range(10):
            t = datasim.Perturbation.sample(rng).matrix(61.3, 44.8)
            img2, flow, valid = datasim.make_pair(img, t)
            back = datasim.warp_back(img2, flow)
            # image 2 is valid where T⁻¹(q) is inside image 1; bilinear taps need a margin of 2 px
            inner = erode(valid, 2)
            self.assertGreater(float(inner.float().mean()), 0.5)
            err = (back - img).abs().amax(0)[inner]
            self.assertLess(float(err.max()), 1e-4)

    def test_warp_back_on_a_textured_image(self):
        h, w = 96, 128
        img = torch.nn.functional.avg_pool2d(torch.rand(1, 3, h + 2, w + 2, generator=torch.Generator().manual_seed(1),
                                                        dtype=torch.float64), 3, stride=1)[0]
        t = datasim.Perturbation(1.04, math.radians(-4.0), 7.0, -9.0).matrix(w / 2, h / 2)
        img2, flow, valid = datasim.make_pair(img, t)
        back = datasim.warp_back(img2, flow)
        inner = erode(valid, 2)
        err_warped = float((back - img).abs()[:, inner].mean())
        err_unwarped = float((img2 - img).abs()[:, inner].mean())
        self.assertLess(err_warped, 0.25 * err_unwarped)

    def test_ranges(self):
        rng = np.random.default_rng(0)
        for _ in range(200):
            p = datasim.Perturbation.sample(rng)
            self.assertTrue(0.95 <= p.scale <= 1.05)
            self.assertLessEqual(abs(math.degrees(p.rotation_rad)), 5.0)
            self.assertLessEqual(max(abs(p.tx), abs(p.ty)), 10.0)
        # at the principal point the flow is the translation alone
        t = datasim.Perturbation(1.03, 0.05, 4.0, -2.0).matrix(10.0, 20.0)
        fx, fy = datasim.apply(t, torch.tensor(10.0, dtype=torch.float64), torch.tensor(20.0, dtype=torch.float64))
        self.assertAlmostEqual(float(fx) - 10.0, 4.0, places=9)
        self.assertAlmostEqual(float(fy) - 20.0, -2.0, places=9)


if __name__ == "__main__":
    unittest.main()
