//! Is there room in `/dev/shm` for every segment the configuration needs?

use std::path::Path;

use semshare_proto::{
    FRAMES_SERVICE, FramePairHeader, HEARTBEAT_SERVICE, LABELS_SERVICE, LabelMapHeader,
    PixelFormat, REJECTED_FRAMES_SERVICE, RejectedFrameEvent, StatusHeartbeat,
};

use crate::config::ServeConfig;

/// What iceoryx2's management segments and per-sample bookkeeping need on top of the samples.
const MANAGEMENT_BYTES: u64 = 4 << 20;

/// `/dev/shm` cannot hold the configured segments.
#[derive(Debug, thiserror::Error)]
pub enum ShmCheckError {
    /// `statvfs` failed.
    #[error("cannot query free space of {path}: {source}")]
    Query {
        /// The file system.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Too little space: the first frame would die of SIGBUS instead.
    #[error(
        "{path} has {available} B free, the configured services need {needed} B \
         (frame pairs, label maps, status); enlarge it (e.g. `mount -o remount,size=... {path}`) \
         or configure smaller images"
    )]
    TooSmall {
        /// The file system.
        path: String,
        /// Bytes needed.
        needed: u64,
        /// Bytes free for unprivileged users.
        available: u64,
    },
}

/// Bytes of shared memory all services of `config` preallocate: the sensor's frames publisher
/// (sized for the largest packed pair the rig accepts: per camera, the largest image over the
/// accepted pixel formats, RGB8/BGR8's `3·w·h` before NV12's `1.5·w·h`), both label publishers
/// and the status services, plus iceoryx2's own bookkeeping.
pub fn shm_bytes_needed(config: &ServeConfig) -> u64 {
    let accepted = config.rig_limits().accepted_formats;
    let image = |(width, height): (u32, u32)| {
        PixelFormat::ALL
            .into_iter()
            .filter(|&format| accepted.contains(format))
            .map(|format| format.stored_rows(height) * format.min_row_stride(width))
            .max()
            .unwrap_or(0)
    };
    let pair = image(config.cameras[0]) + image(config.cameras[1]);
    let frames =
        FRAMES_SERVICE.preallocated_samples() as u64 * (pair + FramePairHeader::SIZE as u64);
    let labels: u64 = config
        .cameras
        .iter()
        .map(|&(width, height)| {
            LABELS_SERVICE.preallocated_samples() as u64
                * (u64::from(width) * u64::from(height) + LabelMapHeader::SIZE as u64)
        })
        .sum();
    let status = HEARTBEAT_SERVICE.preallocated_samples() as u64 * StatusHeartbeat::SIZE as u64
        + REJECTED_FRAMES_SERVICE.preallocated_samples() as u64 * RejectedFrameEvent::SIZE as u64;
    frames + labels + status + MANAGEMENT_BYTES
}

/// Checks that the file system at `path` has `needed` bytes free.
pub fn check_shm_capacity(path: &Path, needed: u64) -> Result<u64, ShmCheckError> {
    let stat = rustix::fs::statvfs(path).map_err(|err| ShmCheckError::Query {
        path: path.display().to_string(),
        source: err.into(),
    })?;
    let available = stat.f_bavail.saturating_mul(stat.f_frsize);
    if available < needed {
        return Err(ShmCheckError::TooSmall {
            path: path.display().to_string(),
            needed,
            available,
        });
    }
    Ok(available)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_system_smaller_than_needed_is_named_with_both_sizes() {
        let err = check_shm_capacity(Path::new("/"), u64::MAX).unwrap_err();
        let message = err.to_string();
        assert!(message.contains(&u64::MAX.to_string()), "{message}");
        assert!(message.contains("B free"), "{message}");
        assert!(check_shm_capacity(Path::new("/"), 1).is_ok());
    }

    #[test]
    fn the_default_rig_needs_what_the_proto_settings_reserve() {
        let config = ServeConfig::from_toml_str("", None).unwrap();
        let pair = 2 * 960 * 604 * 3;
        assert!(shm_bytes_needed(&config) > 7 * pair);
        assert!(shm_bytes_needed(&config) < 7 * pair + 2 * 9 * 960 * 604 + (5 << 20));
    }
}
