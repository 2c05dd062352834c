//! The frame pairs `publish` and `bench` send: a PNG folder (looped) or a moving pattern, in
//! the chosen pixel format.

use std::path::Path;

use anyhow::{Result, ensure};
use semshare_client::proto::{CameraId, PixelFormat, monotonic_now_ns};
use semshare_client::{
    FramePairPublishError, ImageGeometry, ImageWriteError, ImageWriter, PublishedPair,
    SensorClient, SensorGeometry,
};

use crate::images::{RgbImage, encode_packed, load_pair_folder, pattern_rgb, rgb_to_ycbcr};

#[derive(Debug)]
pub struct FrameSource {
    format: PixelFormat,
    /// (width, height) per camera, in [`CameraId`] order.
    sizes: [(u32, u32); 2],
    images: Images,
}

#[derive(Debug)]
enum Images {
    /// The folder's pairs, each image converted to the source's format once at load, rows packed.
    Folder(Vec<[Vec<u8>; 2]>),
    /// The moving test pattern, converted while it is written into the loaned sample.
    Pattern,
}

impl FrameSource {
    /// The folder if given, else the pattern (CAM-60 at `pattern60` or the same size), sent as
    /// `format`.
    pub fn new(
        images: Option<&Path>,
        pattern: Option<(u32, u32)>,
        pattern60: Option<(u32, u32)>,
        format: PixelFormat,
    ) -> Result<FrameSource> {
        let (sizes, images) = match (images, pattern) {
            (Some(dir), _) => return FrameSource::from_pairs(load_pair_folder(dir)?, format),
            (None, Some(size)) => {
                let sizes = [size, pattern60.unwrap_or(size)];
                check_sizes(format, sizes)?;
                (sizes, Images::Pattern)
            }
            (None, None) => anyhow::bail!("give --images DIR or --pattern WxH"),
        };
        Ok(FrameSource {
            format,
            sizes,
            images,
        })
    }

    /// Decoded RGB pairs (a folder's, or `publish --sim`'s rendered sequence), converted to
    /// `format` once; all pairs have the first pair's sizes.
    pub fn from_pairs(pairs: Vec<[RgbImage; 2]>, format: PixelFormat) -> Result<FrameSource> {
        ensure!(!pairs.is_empty(), "no frame pairs to send");
        let sizes = [0, 1].map(|c| (pairs[0][c].width, pairs[0][c].height));
        check_sizes(format, sizes)?;
        let encoded = pairs
            .iter()
            .map(|pair| {
                [0, 1].map(|c| {
                    let image = &pair[c];
                    encode_packed(&image.pixels, image.width, image.height, format)
                })
            })
            .collect();
        Ok(FrameSource {
            format,
            sizes,
            images: Images::Folder(encoded),
        })
    }

    pub fn geometry(&self) -> SensorGeometry {
        let [(w120, h120), (w60, h60)] = self.sizes;
        SensorGeometry::new(
            ImageGeometry::packed(w120, h120, self.format),
            ImageGeometry::packed(w60, h60, self.format),
        )
    }

    /// The pixel format sent.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// `WxH` of CAM-120 (and `+WxH` of CAM-60 when it differs).
    pub fn describe(&self) -> String {
        let [a, b] = self
            .sizes
            .map(|(width, height)| format!("{width}x{height}"));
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
            match &self.images {
                Images::Folder(pairs) => {
                    let images = &pairs[(index % pairs.len() as u64) as usize];
                    for camera in CameraId::ALL {
                        pair.image(camera).write_image(&images[camera.index()])?;
                    }
                }
                Images::Pattern => {
                    for camera in CameraId::ALL {
                        let (width, height) = self.sizes[camera.index()];
                        write_pattern(pair.image(camera), self.format, width, height, index)?;
                    }
                }
            }
            let captured_ns = monotonic_now_ns();
            fill_ns = captured_ns - fill_start_ns;
            for camera in CameraId::ALL {
                pair.image(camera).set_capture_timestamp_ns(captured_ns);
            }
            Ok::<(), ImageWriteError>(())
        })?;
        Ok((published, fill_ns))
    }
}

/// NV12 images need even sizes; say so before anything is opened.
fn check_sizes(format: PixelFormat, sizes: [(u32, u32); 2]) -> Result<()> {
    if format == PixelFormat::Nv12 {
        for (width, height) in sizes {
            ensure!(
                width.is_multiple_of(2) && height.is_multiple_of(2),
                "NV12 needs even image sizes; {width}x{height} is odd"
            );
        }
    }
    Ok(())
}

/// Writes frame `frame` of the test pattern into `image` as `format`, row by row, computing
/// each byte from the pattern's RGB (no buffer).
fn write_pattern(
    image: &mut ImageWriter<'_>,
    format: PixelFormat,
    width: u32,
    height: u32,
    frame: u64,
) -> Result<(), ImageWriteError> {
    let rgb = |x: usize, y: usize| pattern_rgb(width, height, frame, x, y);
    let height = height as usize;
    match format {
        PixelFormat::Rgb8 => {
            for y in 0..height {
                image.write_row_from_fn(|i| rgb(i / 3, y)[i % 3])?;
            }
        }
        PixelFormat::Bgr8 => {
            for y in 0..height {
                image.write_row_from_fn(|i| rgb(i / 3, y)[2 - i % 3])?;
            }
        }
        PixelFormat::Nv12 => {
            for y in 0..height {
                image.write_row_from_fn(|x| rgb_to_ycbcr(rgb(x, y))[0])?;
            }
            // Chroma of each 2×2 block from its top-left pixel, where the daemon reads it.
            for block_row in 0..height / 2 {
                image.write_row_from_fn(|i| rgb_to_ycbcr(rgb(i & !1, 2 * block_row))[1 + i % 2])?;
            }
        }
    }
    Ok(())
}
