//! The architecture options of [`PwcNet`](super::PwcNet), as `semshare_train.pwcnet.PwcConfig`.

/// Cost volume displacements per axis and direction (NVlabs' `md = 4`: 81 channels).
pub const MAX_DISPLACEMENT: usize = 4;
/// The network predicts flow divided by this (NVlabs' `div_flow`).
pub const DIV_FLOW: f32 = 20.0;
/// The network's input sides must be multiples of this (six stride-2 levels).
pub const OUTPUT_STRIDE: usize = 64;
/// Dilations of the context network's `dc_conv1` … `dc_conv6`.
pub const CONTEXT_DILATIONS: [usize; 6] = [1, 2, 4, 8, 16, 1];
/// The pyramid's coarsest level.
pub const COARSEST_LEVEL: usize = 6;

/// PWC-Net options. [`PwcConfig::nvlabs`] loads ptlflow's `pwcnet` (NVlabs PWC-Net-DC)
/// weights unchanged; [`PwcConfig::lite`] is the authors' reduced network, the speed default.
#[derive(Clone, Debug, PartialEq)]
pub struct PwcConfig {
    /// Dense connections in the flow decoders (`x = cat(conv(x), x)`).
    pub dense: bool,
    /// The dilated context network (`dc_conv1` … `dc_conv7`) refining the finest flow.
    pub context: bool,
    /// The finest level estimated, 2 (1/4 resolution) … 6 (1/64).
    pub finest_level: usize,
    /// Feature channels of pyramid levels 1 … 6.
    pub pyramid_channels: [usize; 6],
    /// Output channels of `conv{l}_0` … `conv{l}_4`.
    pub decoder_channels: [usize; 5],
    /// Output channels of `dc_conv1` … `dc_conv6`.
    pub context_channels: [usize; 6],
    /// The flow's working resolution as a fraction of the camera resolution (the network's
    /// input is then rounded up to multiples of [`OUTPUT_STRIDE`]).
    pub working_scale: f32,
}

/// A [`PwcConfig`] that cannot describe a network.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PwcConfigError {
    /// `finest_level` is outside 2 … 6.
    #[error("finest_level {0} is outside 2..=6")]
    FinestLevel(usize),
    /// A layer would have no channels.
    #[error("{0} has a zero channel count")]
    ZeroChannels(&'static str),
    /// `working_scale` is not a positive finite number at most 1.
    #[error("working_scale {0} is not in (0, 1]")]
    WorkingScale(f32),
}

impl PwcConfig {
    /// NVlabs' PWC-Net-DC, as ptlflow's `pwcnet`: dense, context network, flow at 1/4,
    /// pyramid 16-32-64-96-128-196.
    pub fn nvlabs() -> PwcConfig {
        PwcConfig {
            dense: true,
            context: true,
            finest_level: 2,
            pyramid_channels: [16, 32, 64, 96, 128, 196],
            decoder_channels: [128, 128, 96, 64, 32],
            context_channels: [128, 128, 128, 96, 64, 32],
            working_scale: 0.4,
        }
    }

    /// The authors' reduced PWC-Net: no dense connections, no context network, flow at 1/4,
    /// pyramid 16-32-64-96-128-192.
    pub fn lite() -> PwcConfig {
        PwcConfig {
            dense: false,
            context: false,
            pyramid_channels: [16, 32, 64, 96, 128, 192],
            ..PwcConfig::nvlabs()
        }
    }

    /// Checks that the options describe a network.
    pub fn validate(&self) -> Result<(), PwcConfigError> {
        if !(2..=COARSEST_LEVEL).contains(&self.finest_level) {
            return Err(PwcConfigError::FinestLevel(self.finest_level));
        }
        if self.pyramid_channels.contains(&0) {
            return Err(PwcConfigError::ZeroChannels("pyramid_channels"));
        }
        if self.decoder_channels.contains(&0) {
            return Err(PwcConfigError::ZeroChannels("decoder_channels"));
        }
        if self.context && self.context_channels.contains(&0) {
            return Err(PwcConfigError::ZeroChannels("context_channels"));
        }
        if !(self.working_scale > 0.0 && self.working_scale <= 1.0) {
            return Err(PwcConfigError::WorkingScale(self.working_scale));
        }
        Ok(())
    }

    /// Channels entering `conv{level}_0`: the cost volume, and below level 6 the image-1
    /// features, the upsampled flow and the upsampled features (2 + 2).
    pub fn decoder_input_channels(&self, level: usize) -> usize {
        let cost = super::cost_volume_channels(MAX_DISPLACEMENT);
        if level == COARSEST_LEVEL {
            cost
        } else {
            cost + self.pyramid_channels[level - 1] + 4
        }
    }

    /// Input channels of `conv{level}_0` … `conv{level}_4`.
    pub fn decoder_conv_inputs(&self, level: usize) -> [usize; 5] {
        let mut width = self.decoder_input_channels(level);
        std::array::from_fn(|i| {
            let cin = width;
            width = if self.dense {
                width + self.decoder_channels[i]
            } else {
                self.decoder_channels[i]
            };
            cin
        })
    }

    /// Channels of the decoder's output `x` (what `predict_flow`, `upfeat` and `dc_conv1` read).
    pub fn decoder_output_channels(&self, level: usize) -> usize {
        if self.dense {
            self.decoder_input_channels(level) + self.decoder_channels.iter().sum::<usize>()
        } else {
            self.decoder_channels[4]
        }
    }

    /// The camera image scaled by `working_scale` (rounded to the nearest pixel, at least 1).
    pub fn working_size(&self, height: usize, width: usize) -> (usize, usize) {
        let scale = |v: usize| ((v as f64 * f64::from(self.working_scale)).round() as usize).max(1);
        (scale(height), scale(width))
    }
}

/// The network input size for an image: each side rounded up to a multiple of
/// [`OUTPUT_STRIDE`] (ptlflow's `InputScaler(stride=64)`).
pub fn network_size(height: usize, width: usize) -> (usize, usize) {
    (
        height.div_ceil(OUTPUT_STRIDE).max(1) * OUTPUT_STRIDE,
        width.div_ceil(OUTPUT_STRIDE).max(1) * OUTPUT_STRIDE,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nvlabs_channels_match_ptlflow() {
        let cfg = PwcConfig::nvlabs();
        // ptlflow: od = nd + C + 4, dd = cumsum(128, 128, 96, 64, 32).
        assert_eq!(cfg.decoder_input_channels(6), 81);
        assert_eq!(cfg.decoder_input_channels(5), 81 + 128 + 4);
        assert_eq!(cfg.decoder_input_channels(2), 81 + 32 + 4);
        assert_eq!(cfg.decoder_conv_inputs(6), [81, 209, 337, 433, 497]);
        assert_eq!(cfg.decoder_output_channels(6), 529);
        assert_eq!(cfg.decoder_output_channels(2), 117 + 448);
        assert_eq!(cfg.validate(), Ok(()));
    }

    #[test]
    fn lite_decoder_is_a_chain() {
        let cfg = PwcConfig::lite();
        assert_eq!(cfg.decoder_conv_inputs(3), [81 + 64 + 4, 128, 128, 96, 64]);
        assert_eq!(cfg.decoder_output_channels(3), 32);
        assert_eq!(cfg.validate(), Ok(()));
    }

    #[test]
    fn invalid_options_are_rejected() {
        let bad_level = PwcConfig {
            finest_level: 1,
            ..PwcConfig::lite()
        };
        assert_eq!(bad_level.validate(), Err(PwcConfigError::FinestLevel(1)));
        let mut zero = PwcConfig::nvlabs();
        zero.decoder_channels[2] = 0;
        assert_eq!(
            zero.validate(),
            Err(PwcConfigError::ZeroChannels("decoder_channels"))
        );
        let scale = PwcConfig {
            working_scale: 0.0,
            ..PwcConfig::nvlabs()
        };
        assert_eq!(scale.validate(), Err(PwcConfigError::WorkingScale(0.0)));
    }

    #[test]
    fn sizes() {
        assert_eq!(network_size(97, 151), (128, 192));
        assert_eq!(network_size(128, 64), (128, 64));
        assert_eq!(PwcConfig::nvlabs().working_size(1208, 1920), (483, 768));
        assert_eq!(network_size(483, 768), (512, 768));
    }
}
