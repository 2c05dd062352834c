//! Which SIMD instruction set the kernels use, detected once at start.
//!
//! Every kernel takes an [`Isa`], a token that can only be made for a level the running CPU
//! supports, so the `unsafe` `#[target_feature]` paths behind it are sound. The process-wide
//! choice ([`Isa::selected`]) is the best level the CPU has, unless the environment variable
//! `SEMSHARE_KERNELS` (`avx512`, `avx2`, `portable`) forces one — that is how the tests run every
//! path on one machine.

use std::fmt;
use std::sync::OnceLock;

/// Environment variable that forces a kernel path.
pub const KERNELS_ENV: &str = "SEMSHARE_KERNELS";

/// A kernel path, from the most portable to the widest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum IsaLevel {
    /// Plain Rust, whatever the compiler's baseline target gives.
    Portable,
    /// 256-bit AVX2 with fused multiply-add.
    Avx2Fma,
    /// 512-bit AVX-512 (F, BW, DQ, VL) with fused multiply-add.
    Avx512,
}

impl IsaLevel {
    /// All levels, portable first.
    pub const ALL: [IsaLevel; 3] = [IsaLevel::Portable, IsaLevel::Avx2Fma, IsaLevel::Avx512];

    /// The name used by `SEMSHARE_KERNELS` and in logs.
    pub fn name(self) -> &'static str {
        match self {
            IsaLevel::Portable => "portable",
            IsaLevel::Avx2Fma => "avx2",
            IsaLevel::Avx512 => "avx512",
        }
    }

    /// Parses a `SEMSHARE_KERNELS` value.
    pub fn parse(name: &str) -> Option<IsaLevel> {
        IsaLevel::ALL
            .into_iter()
            .find(|level| level.name().eq_ignore_ascii_case(name.trim()))
    }

    /// Whether the running CPU can execute this level.
    pub fn is_supported(self) -> bool {
        match self {
            IsaLevel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            IsaLevel::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            IsaLevel::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

impl fmt::Display for IsaLevel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Proof that the running CPU supports a kernel level; kernels dispatch on it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Isa(IsaLevel);

/// The CPU lacks the requested kernel level.
#[derive(Debug, thiserror::Error)]
#[error("kernel path `{0}` is not supported by this CPU")]
pub struct IsaUnsupportedError(pub IsaLevel);

/// `SEMSHARE_KERNELS` names a level that does not exist or that the CPU lacks.
#[derive(Debug, thiserror::Error)]
pub enum IsaSelectError {
    /// The value is not one of `avx512`, `avx2`, `portable`.
    #[error("{KERNELS_ENV}={0:?} is not one of avx512, avx2, portable")]
    UnknownName(String),
    /// The value names a level this CPU cannot run.
    #[error("{KERNELS_ENV}: {0}")]
    Unsupported(#[from] IsaUnsupportedError),
}

impl Isa {
    /// The token for `level`, if this CPU supports it.
    pub fn new(level: IsaLevel) -> Result<Isa, IsaUnsupportedError> {
        if level.is_supported() {
            Ok(Isa(level))
        } else {
            Err(IsaUnsupportedError(level))
        }
    }

    /// The portable path, always available.
    pub fn portable() -> Isa {
        Isa(IsaLevel::Portable)
    }

    /// The widest level this CPU supports.
    pub fn best() -> Isa {
        IsaLevel::ALL
            .into_iter()
            .rev()
            .find(|level| level.is_supported())
            .map(Isa)
            .unwrap_or(Isa(IsaLevel::Portable))
    }

    /// Every level this CPU supports, portable first: what the property tests iterate over.
    pub fn all_supported() -> Vec<Isa> {
        IsaLevel::ALL
            .into_iter()
            .filter(|level| level.is_supported())
            .map(Isa)
            .collect()
    }

    /// The level from `SEMSHARE_KERNELS`, or the best one when it is unset.
    pub fn from_env() -> Result<Isa, IsaSelectError> {
        match std::env::var(KERNELS_ENV) {
            Ok(name) if !name.trim().is_empty() => {
                let level = IsaLevel::parse(&name).ok_or(IsaSelectError::UnknownName(name))?;
                Ok(Isa::new(level)?)
            }
            _ => Ok(Isa::best()),
        }
    }

    /// The process-wide choice, made once and logged at INFO. An invalid `SEMSHARE_KERNELS`
    /// is logged as an error and the best level is used instead; call [`Isa::from_env`] first
    /// to turn that into a hard error.
    pub fn selected() -> Isa {
        static SELECTED: OnceLock<Isa> = OnceLock::new();
        *SELECTED.get_or_init(|| {
            let isa = Isa::from_env().unwrap_or_else(|err| {
                tracing::error!("{err}; using the best supported kernels");
                Isa::best()
            });
            tracing::info!(kernels = %isa.level(), "kernel path selected");
            isa
        })
    }

    /// The level this token stands for.
    pub fn level(self) -> IsaLevel {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for level in IsaLevel::ALL {
            assert_eq!(IsaLevel::parse(level.name()), Some(level));
        }
        assert_eq!(IsaLevel::parse(" AVX512 "), Some(IsaLevel::Avx512));
        assert_eq!(IsaLevel::parse("sse9"), None);
    }

    #[test]
    fn portable_is_always_supported_and_listed_first() {
        let all = Isa::all_supported();
        assert_eq!(all[0].level(), IsaLevel::Portable);
        assert!(all.contains(&Isa::best()));
    }
}
