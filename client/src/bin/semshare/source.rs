//! The frame pairs `publish` and `bench` send: a PNG folder (looped) or a moving pattern.

use std::path::Path;

use anyhow::Result;
use semshare_client::proto::{CameraId, monotonic_now_ns};
use semshare_client::{FramePairPublishError, PublishedPair, SensorClient, SensorGeometry};

use crate::images::{RgbImage, load_pair_folder, pattern_byte};

#[derive(Debug)]
pub enum FrameSource {
    Folder(Vec<[RgbImage; 2]>),
    Pattern { sizes: [(u32, u32); 2] },
}

impl FrameSource {
    /// The folder if given, else the pattern (CAM-60 at `pattern60` or the same size).
    pub fn new(
        images: Option<&Path>,
        pattern: Option<(u32, u32)>,
        pattern60: Option<(u32, u32)>,
    ) -> Result<FrameSource> {
        match (images, pattern) {
            (Some(dir), _) => Ok(FrameSource::Folder(load_pair_folder(dir)?)),
            (None, Some(size)) => Ok(FrameSource::Pattern {
                sizes: [size, pattern60.unwrap_or(size)],
            }),
            (None, None) => anyhow::bail!("give --images DIR or --pattern WxH"),
        }
    }

    pub fn geometry(&self) -> SensorGeometry {
        match self {
            FrameSource::Folder(pairs) => SensorGeometry::rgb(
                (pairs[0][0].width, pairs[0][0].height),
                (pairs[0][1].width, pairs[0][1].height),
            ),
            FrameSource::Pattern { sizes } => SensorGeometry::rgb(sizes[0], sizes[1]),
        }
    }

    /// `WxH` of CAM-120 (and `+WxH` of CAM-60 when it differs).
    pub fn describe(&self) -> String {
        let geometry = self.geometry();
        let [a, b] = geometry
            .cameras
            .map(|c| format!("{}x{}", c.width, c.height));
        if a == b { a } else { format!("{a}+{b}") }
    }

    /// Publishes frame `index` (the folder loops). Both capture timestamps are taken when the
    /// fill is complete, right before the header is written and the pair sent, as a camera
    /// stamps a finished exposure: the fill itself is returned separately (ns).
    pub fn publish(
        &self,
        sensor: &mut SensorClient,
        index: u64,
    ) -> Result<(PublishedPair, u64), FramePairPublishError> {
        let mut fill_ns = 0;
        let published = sensor.publish_with(|pair| {
            let fill_start_ns = monotonic_now_ns();
            match self {
                FrameSource::Folder(pairs) => {
                    let images = &pairs[(index % pairs.len() as u64) as usize];
                    for camera in CameraId::ALL {
                        pair.image(camera)
                            .write_image(&images[camera.index()].pixels)?;
                    }
                }
                FrameSource::Pattern { sizes } => {
                    for camera in CameraId::ALL {
                        let (width, height) = sizes[camera.index()];
                        let image = pair.image(camera);
                        for y in 0..height as usize {
                            image
                                .write_row_from_fn(|i| pattern_byte(width, height, index, y, i))?;
                        }
                    }
                }
            }
            let captured_ns = monotonic_now_ns();
            fill_ns = captured_ns - fill_start_ns;
            for camera in CameraId::ALL {
                pair.image(camera).set_capture_timestamp_ns(captured_ns);
            }
            Ok::<(), semshare_client::ImageWriteError>(())
        })?;
        Ok((published, fill_ns))
    }
}
