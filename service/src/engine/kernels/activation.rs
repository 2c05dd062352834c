//! Element-wise activations, with PyTorch's exact definitions.

/// An activation fused into the kernel that produces its input.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Activation {
    /// Identity.
    #[default]
    None,
    /// `max(x, 0)`.
    Relu,
    /// `x · relu6(x + 3) / 6` (`nn.Hardswish`).
    Hardswish,
    /// `relu6(x + 3) / 6` (`nn.Hardsigmoid`).
    Hardsigmoid,
    /// `1 / (1 + exp(-x))` (`nn.Sigmoid`).
    Sigmoid,
    /// `x` if `x ≥ 0`, else `slope · x` (`nn.LeakyReLU(slope)`).
    LeakyRelu(f32),
}

impl Activation {
    /// The activation of one value; the definition every fast path must match.
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            Activation::Relu => x.max(0.0),
            // PyTorch computes x * min(max(x + 3, 0), 6) / 6.
            Activation::Hardswish => x * (x + 3.0).clamp(0.0, 6.0) / 6.0,
            Activation::Hardsigmoid => (x + 3.0).clamp(0.0, 6.0) / 6.0,
            Activation::Sigmoid => 1.0 / (1.0 + (-x).exp()),
            Activation::LeakyRelu(slope) => {
                if x >= 0.0 {
                    x
                } else {
                    x * slope
                }
            }
        }
    }

    /// Applies the activation to every value in place (scalar; for small vectors).
    pub fn apply_slice(self, values: &mut [f32]) {
        if self == Activation::None {
            return;
        }
        for v in values {
            *v = self.apply(*v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_pytorch_definitions_at_known_points() {
        assert_eq!(Activation::Relu.apply(-2.0), 0.0);
        assert_eq!(Activation::Hardswish.apply(-3.5), 0.0);
        assert_eq!(Activation::Hardswish.apply(1.0), 1.0 * 4.0 / 6.0);
        assert_eq!(Activation::Hardswish.apply(4.0), 4.0);
        assert_eq!(Activation::Hardsigmoid.apply(0.0), 0.5);
        assert_eq!(Activation::Hardsigmoid.apply(3.5), 1.0);
        assert!((Activation::Sigmoid.apply(0.0) - 0.5).abs() < 1e-7);
        assert_eq!(Activation::LeakyRelu(0.1).apply(-2.0), -0.2);
        assert_eq!(Activation::None.apply(-7.25), -7.25);
    }
}
