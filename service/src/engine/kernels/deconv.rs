//! Transposed convolution 4×4, stride 2, padding 1 (`nn.ConvTranspose2d(cin, cout, 4, 2, 1)`,
//! PWC-Net's `deconv` and `upfeat` layers), which doubles the spatial size.
//!
//! Fast path: output pixel `(2a + py, 2b + px)` only receives kernel rows `ky ≡ py + 1 (mod 2)`
//! and columns likewise, so each of the four output phases `(py, px)` is an ordinary 2×2,
//! stride-1 convolution of the input (input rows `a − 1 + py + ty`, kernel row
//! `ky = 3 − py − 2·ty`, `ty ∈ {0, 1}`). Each phase's weights are packed once into a
//! [`PackedB`] and the phases run through the implicit-GEMM row driver of
//! [`conv`](super::conv), writing every other output pixel (`ldc = 2·cout`).

use super::Activation;
use super::conv::{ConvRow, conv_row};
use super::gemm::{PackedB, rows_per_task};
use crate::engine::{Isa, Shape};
use rayon::prelude::*;

/// Weights of a 4×4 stride-2 padding-1 transposed convolution, packed per output phase.
#[derive(Clone, Debug)]
pub struct ConvTranspose2dWeights {
    in_channels: usize,
    out_channels: usize,
    /// Phase `py·2 + px`: rows `(ty·2 + tx)·cin + ci`, columns the output channels.
    phases: [PackedB; 4],
    bias: Option<Vec<f32>>,
}

/// The kernel index that phase `phase` (0 or 1) applies at window position `t` (0 or 1).
const fn phase_tap(phase: usize, t: usize) -> usize {
    3 - phase - 2 * t
}

impl ConvTranspose2dWeights {
    /// Packs a PyTorch weight `[cin][cout][4][4]` (IOHW) and an optional bias of `cout` values.
    ///
    /// # Panics
    /// If a slice has the wrong length.
    pub fn from_pytorch(
        in_channels: usize,
        out_channels: usize,
        weight_iohw: &[f32],
        bias: Option<&[f32]>,
    ) -> ConvTranspose2dWeights {
        assert_eq!(
            weight_iohw.len(),
            in_channels * out_channels * 16,
            "ConvTranspose2dWeights: weight must be [{in_channels}][{out_channels}][4][4]"
        );
        if let Some(bias) = bias {
            assert_eq!(
                bias.len(),
                out_channels,
                "ConvTranspose2dWeights: bias must have {out_channels} values"
            );
        }
        let phases = std::array::from_fn(|phase| {
            let (py, px) = (phase / 2, phase % 2);
            PackedB::from_fn(4 * in_channels, out_channels, |row, co| {
                let (tap, ci) = (row / in_channels, row % in_channels);
                let (ky, kx) = (phase_tap(py, tap / 2), phase_tap(px, tap % 2));
                weight_iohw[((ci * out_channels + co) * 4 + ky) * 4 + kx]
            })
        });
        ConvTranspose2dWeights {
            in_channels,
            out_channels,
            phases,
            bias: bias.map(<[f32]>::to_vec),
        }
    }

    /// Input channels.
    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }
}

/// `out = activation(conv_transpose2d(input, weights, stride 2, padding 1) + bias)`, NHWC;
/// `out_shape` must be `(2h, 2w, cout)`. Runs in rayon's current pool (split over input rows).
///
/// # Panics
/// If a shape or slice length does not match.
pub fn conv_transpose_4x4_s2(
    isa: Isa,
    input: &[f32],
    in_shape: Shape,
    weights: &ConvTranspose2dWeights,
    out: &mut [f32],
    out_shape: Shape,
    activation: Activation,
) {
    assert_eq!(
        in_shape.c, weights.in_channels,
        "conv_transpose_4x4_s2: input channels differ from the weights'"
    );
    assert_eq!(
        out_shape,
        Shape::new(2 * in_shape.h, 2 * in_shape.w, weights.out_channels),
        "conv_transpose_4x4_s2: output shape must be (2h, 2w, cout)"
    );
    assert_eq!(
        input.len(),
        in_shape.len(),
        "conv_transpose_4x4_s2: input length"
    );
    assert_eq!(
        out.len(),
        out_shape.len(),
        "conv_transpose_4x4_s2: output length"
    );
    if out.is_empty() {
        return;
    }
    let cout = out_shape.c;
    let out_row_len = out_shape.w * cout;
    // Input row a produces output rows 2a and 2a + 1.
    let run_rows = |a0: usize, out_rows: &mut [f32]| {
        for (i, row_pair) in out_rows.chunks_exact_mut(2 * out_row_len).enumerate() {
            let a = a0 + i;
            for (phase, packed) in weights.phases.iter().enumerate() {
                let (py, px) = (phase / 2, phase % 2);
                let row = ConvRow {
                    input: input.as_ptr(),
                    in_h: in_shape.h,
                    in_w: in_shape.w,
                    pixel_stride: in_shape.c,
                    channel_offset: 0,
                    cin: in_shape.c,
                    kernel_h: 2,
                    kernel_w: 2,
                    stride_w: 1,
                    dilation_h: 1,
                    dilation_w: 1,
                    iy0: a as isize - 1 + py as isize,
                    x_origin: px as isize - 1,
                    out_w: in_shape.w,
                    packed,
                    bias: weights
                        .bias
                        .as_ref()
                        .map_or(std::ptr::null(), |b| b.as_ptr()),
                    activation,
                };
                let first = py * out_row_len + px * cout;
                // SAFETY: `input` holds `in_shape` (asserted) as `ConvRow` describes; the phase
                // matrix has 2·2·cin rows; output pixels (2a + py, 2b + px), b < w, are at
                // `first + b·2·cout` inside this task's row pair; the bias holds cout values.
                unsafe { conv_row(isa, &row, row_pair[first..].as_mut_ptr(), 2 * cout) };
            }
        }
    };
    let flops_per_row = 2 * 2 * out_shape.w * cout * 4 * in_shape.c;
    let rows_per_task = rows_per_task(in_shape.h, flops_per_row, 1);
    if rows_per_task >= in_shape.h {
        run_rows(0, out);
    } else {
        out.par_chunks_mut(rows_per_task * 2 * out_row_len)
            .enumerate()
            .for_each(|(task, rows)| run_rows(task * rows_per_task, rows));
    }
}

/// Plain scalar definitions.
pub mod reference {
    use crate::engine::Shape;
    use crate::engine::kernels::Activation;

    /// The textbook scatter: `out[oy][ox][co] = act(bias[co] + Σ in[iy][ix][ci] ·
    /// w[ci][co][ky][kx])` over `oy = 2·iy − 1 + ky`, `ox = 2·ix − 1 + kx` inside the output;
    /// accumulates in `f64`. `weight_iohw` is PyTorch's `[cin][cout][4][4]`.
    pub fn conv_transpose_4x4_s2(
        input: &[f32],
        in_shape: Shape,
        weight_iohw: &[f32],
        bias: Option<&[f32]>,
        out: &mut [f32],
        activation: Activation,
    ) {
        let (oh, ow, cout) = (
            2 * in_shape.h,
            2 * in_shape.w,
            weight_iohw.len() / (16 * in_shape.c.max(1)),
        );
        let mut sum = vec![0.0f64; oh * ow * cout];
        for (o, s) in sum.iter_mut().enumerate() {
            *s = bias.map_or(0.0, |b| f64::from(b[o % cout]));
        }
        for iy in 0..in_shape.h {
            for ix in 0..in_shape.w {
                for ci in 0..in_shape.c {
                    let x = f64::from(input[(iy * in_shape.w + ix) * in_shape.c + ci]);
                    for ky in 0..4 {
                        let oy = (2 * iy + ky) as isize - 1;
                        if oy < 0 || oy >= oh as isize {
                            continue;
                        }
                        for kx in 0..4 {
                            let ox = (2 * ix + kx) as isize - 1;
                            if ox < 0 || ox >= ow as isize {
                                continue;
                            }
                            for co in 0..cout {
                                let w = weight_iohw[((ci * cout + co) * 4 + ky) * 4 + kx];
                                sum[(oy as usize * ow + ox as usize) * cout + co] +=
                                    x * f64::from(w);
                            }
                        }
                    }
                }
            }
        }
        for (o, s) in out.iter_mut().zip(sum) {
            *o = activation.apply(s as f32);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::kernels::gemm::test_util::*;
    use proptest::prelude::*;

    fn check(in_shape: Shape, cout: usize, with_bias: bool, activation: Activation, seed: u64) {
        let out_shape = Shape::new(2 * in_shape.h, 2 * in_shape.w, cout);
        let input = random_values(seed, in_shape.len());
        let weight = random_values(seed ^ 1, in_shape.c * cout * 16);
        let bias = with_bias.then(|| random_values(seed ^ 2, cout));
        let mut expected = vec![0.0; out_shape.len()];
        reference::conv_transpose_4x4_s2(
            &input,
            in_shape,
            &weight,
            bias.as_deref(),
            &mut expected,
            activation,
        );
        let mut magnitude = vec![0.0; out_shape.len()];
        let abs_bias = bias.as_deref().map(abs_all);
        reference::conv_transpose_4x4_s2(
            &abs_all(&input),
            in_shape,
            &abs_all(&weight),
            abs_bias.as_deref(),
            &mut magnitude,
            Activation::None,
        );
        let weights =
            ConvTranspose2dWeights::from_pytorch(in_shape.c, cout, &weight, bias.as_deref());
        for isa in Isa::all_supported() {
            let mut out = vec![f32::NAN; out_shape.len()];
            conv_transpose_4x4_s2(
                isa, &input, in_shape, &weights, &mut out, out_shape, activation,
            );
            let what = format!(
                "{in_shape:?} → {cout}, bias {with_bias}, {activation:?} on {}",
                isa.level()
            );
            assert_close(&out, &expected, &magnitude, &what);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
        #[test]
        fn fast_paths_match_reference(
            h in odd_size(40),
            w in odd_size(40),
            cin in odd_size(70),
            cout in prop_oneof![Just(2usize), odd_size(40)],
            with_bias in any::<bool>(),
            activation in any_activation(),
            seed in any::<u64>(),
        ) {
            check(Shape::new(h, w, cin), cout, with_bias, activation, seed);
        }
    }

    #[test]
    fn pwc_net_shapes_match_reference() {
        // deconv (flow 2 → 2) and upfeat (concatenated features → 2).
        check(Shape::new(15, 24, 2), 2, true, Activation::None, 1);
        check(Shape::new(8, 12, 565), 2, true, Activation::None, 2);
        check(Shape::new(1, 1, 3), 5, false, Activation::LeakyRelu(0.1), 3);
        check(Shape::new(30, 48, 34), 17, true, Activation::Relu, 4);
    }
}
