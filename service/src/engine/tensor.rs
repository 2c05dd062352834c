//! NHWC `f32` tensors, batch 1: an `ndarray` array of shape `(height, width, channels)` in
//! standard (row-major) layout, so a pixel's channels are contiguous.

use ndarray::{Array3, ArrayView3, ArrayViewMut3};

/// Height, width and channels of a batch-1 NHWC tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shape {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels, the innermost (contiguous) dimension.
    pub c: usize,
}

impl Shape {
    /// A shape of `h` rows, `w` columns and `c` channels.
    pub const fn new(h: usize, w: usize, c: usize) -> Shape {
        Shape { h, w, c }
    }

    /// Number of pixels, `h · w`.
    pub const fn pixels(self) -> usize {
        self.h * self.w
    }

    /// Number of elements, `h · w · c`.
    pub const fn len(self) -> usize {
        self.h * self.w * self.c
    }

    /// Whether the shape holds no element.
    pub const fn is_empty(self) -> bool {
        self.len() == 0
    }

    /// The same spatial size with `c` channels.
    pub const fn with_channels(self, c: usize) -> Shape {
        Shape {
            h: self.h,
            w: self.w,
            c,
        }
    }
}

/// An owned NHWC `f32` tensor, batch 1.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    data: Array3<f32>,
}

impl Tensor {
    /// A tensor of zeros.
    pub fn zeros(shape: Shape) -> Tensor {
        Tensor {
            data: Array3::zeros((shape.h, shape.w, shape.c)),
        }
    }

    /// Wraps `data`, `shape.len()` values in HWC order.
    ///
    /// # Panics
    /// If `data.len() != shape.len()`.
    pub fn from_vec(shape: Shape, data: Vec<f32>) -> Tensor {
        assert_eq!(
            data.len(),
            shape.len(),
            "tensor data does not fit {shape:?}"
        );
        Tensor {
            data: Array3::from_shape_vec((shape.h, shape.w, shape.c), data)
                .expect("length checked above"),
        }
    }

    /// Converts from NCHW (PyTorch's layout, batch 1): `data[c][h][w]`.
    pub fn from_nchw(shape: Shape, data: &[f32]) -> Tensor {
        assert_eq!(
            data.len(),
            shape.len(),
            "tensor data does not fit {shape:?}"
        );
        let mut out = Tensor::zeros(shape);
        let dst = out.as_mut_slice();
        for c in 0..shape.c {
            for p in 0..shape.pixels() {
                dst[p * shape.c + c] = data[c * shape.pixels() + p];
            }
        }
        out
    }

    /// The values in NCHW order (PyTorch's layout, batch 1).
    pub fn to_nchw(&self) -> Vec<f32> {
        let shape = self.shape();
        let src = self.as_slice();
        let mut out = vec![0.0; shape.len()];
        for p in 0..shape.pixels() {
            for c in 0..shape.c {
                out[c * shape.pixels() + p] = src[p * shape.c + c];
            }
        }
        out
    }

    /// The tensor's shape.
    pub fn shape(&self) -> Shape {
        let (h, w, c) = self.data.dim();
        Shape { h, w, c }
    }

    /// The values in HWC order.
    pub fn as_slice(&self) -> &[f32] {
        self.data
            .as_slice()
            .expect("tensors are always in standard layout")
    }

    /// The values in HWC order, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        self.data
            .as_slice_mut()
            .expect("tensors are always in standard layout")
    }

    /// An `ndarray` view, `(h, w, c)`.
    pub fn view(&self) -> ArrayView3<'_, f32> {
        self.data.view()
    }

    /// A mutable `ndarray` view, `(h, w, c)`.
    pub fn view_mut(&mut self) -> ArrayViewMut3<'_, f32> {
        self.data.view_mut()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nchw_round_trip() {
        let shape = Shape::new(3, 5, 7);
        let nchw: Vec<f32> = (0..shape.len()).map(|i| i as f32).collect();
        let t = Tensor::from_nchw(shape, &nchw);
        assert_eq!(t.view()[[1, 2, 3]], nchw[3 * 15 + 5 + 2]);
        assert_eq!(t.to_nchw(), nchw);
    }
}
