//! The sensor side: publishing frame pairs into the frames service, written in place.

use core::mem::MaybeUninit;

use iceoryx2::port::LoanError;
use iceoryx2::port::SendError;
use iceoryx2::port::notifier::{Notifier, NotifierNotifyError};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use semshare_proto::{
    CameraFrame, CameraId, FRAMES_EVENT, FRAMES_SERVICE, FramePairHeader, FrameValidationError,
    PixelFormat, RigLimits, RigName, WakeEvent, frames_event_service_name, frames_service_name,
    monotonic_now_ns, open_event, open_pub_sub_slice,
};

use crate::ipc::{IpcSetupError, create_node};

/// Images start at multiples of this many bytes in the payload (the contract's recommendation).
const IMAGE_ALIGNMENT: usize = 64;

/// The format and size of one camera's images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageGeometry {
    /// Pixel columns.
    pub width: u32,
    /// Pixel rows.
    pub height: u32,
    /// How the bytes encode pixels.
    pub pixel_format: PixelFormat,
    /// Bytes between the starts of consecutive rows; at least the format's minimum.
    pub row_stride: u32,
}

impl ImageGeometry {
    /// Rows packed without padding (`row_stride` = the format's minimum).
    ///
    /// # Panics
    /// If a row of `width` pixels needs more than `u32::MAX` bytes (a width above 1.4 billion).
    pub fn packed(width: u32, height: u32, pixel_format: PixelFormat) -> ImageGeometry {
        let row_stride = u32::try_from(pixel_format.min_row_stride(width))
            .expect("a row of an image this wide does not fit a u32 stride");
        ImageGeometry {
            width,
            height,
            pixel_format,
            row_stride,
        }
    }

    /// Packed 8-bit RGB (`RGB3`).
    pub fn rgb(width: u32, height: u32) -> ImageGeometry {
        ImageGeometry::packed(width, height, PixelFormat::Rgb8)
    }

    /// Bytes of pixel data in one stored row (without the stride's padding).
    pub fn row_len(&self) -> usize {
        self.pixel_format.min_row_stride(self.width) as usize
    }

    /// Rows of `row_stride` bytes the image occupies (NV12 adds half the rows for chroma).
    pub fn stored_rows(&self) -> usize {
        self.pixel_format.stored_rows(self.height) as usize
    }

    /// Bytes the image occupies in the payload: stored rows × row stride.
    pub fn image_len(&self) -> usize {
        self.stored_rows() * self.row_stride as usize
    }

    /// Bytes of the image with its rows packed (stored rows × row length).
    pub fn packed_len(&self) -> usize {
        self.stored_rows() * self.row_len()
    }
}

/// What a sensor publishes: both cameras' image geometry and the calibration id.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SensorGeometry {
    /// Per camera, indexed by [`CameraId::index`].
    pub cameras: [ImageGeometry; 2],
    /// Written into every header's `calibration_id`; `0` = unknown.
    pub calibration_id: u64,
}

impl SensorGeometry {
    /// The geometry of a rig delivering `cam120` and `cam60`, calibration unknown.
    pub fn new(cam120: ImageGeometry, cam60: ImageGeometry) -> SensorGeometry {
        SensorGeometry {
            cameras: [cam120, cam60],
            calibration_id: 0,
        }
    }

    /// Packed RGB images of `cam120` and `cam60` (width, height).
    pub fn rgb(cam120: (u32, u32), cam60: (u32, u32)) -> SensorGeometry {
        SensorGeometry::new(
            ImageGeometry::rgb(cam120.0, cam120.1),
            ImageGeometry::rgb(cam60.0, cam60.1),
        )
    }

    /// The geometry of `camera`.
    pub fn camera(&self, camera: CameraId) -> &ImageGeometry {
        &self.cameras[camera.index()]
    }

    /// Where each image lies in the payload: CAM-120 at 0, CAM-60 at the next 64-byte boundary.
    fn layout(&self) -> Result<PayloadLayout, SensorGeometryError> {
        let lengths = self.cameras.map(|camera| camera.image_len());
        let cam60_offset = lengths[0]
            .checked_next_multiple_of(IMAGE_ALIGNMENT)
            .ok_or(SensorGeometryError::TooLarge)?;
        let payload_len = cam60_offset
            .checked_add(lengths[1])
            .ok_or(SensorGeometryError::TooLarge)?;
        let layout = PayloadLayout {
            offsets: [0, cam60_offset],
            lengths,
            payload_len,
        };
        // The sensor's own headers must pass the daemon's checks for a rig of this geometry.
        let rig = RigLimits::new(
            (self.cameras[0].width, self.cameras[0].height),
            (self.cameras[1].width, self.cameras[1].height),
        );
        layout
            .header(0, self.calibration_id, self, [0, 0])
            .validate(payload_len, &rig)
            .map_err(SensorGeometryError::Invalid)?;
        Ok(layout)
    }
}

/// The byte ranges of both images in a frame pair payload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct PayloadLayout {
    offsets: [usize; 2],
    lengths: [usize; 2],
    payload_len: usize,
}

impl PayloadLayout {
    fn header(
        &self,
        sequence: u64,
        calibration_id: u64,
        geometry: &SensorGeometry,
        capture_timestamps_ns: [u64; 2],
    ) -> FramePairHeader {
        let frame = |camera: CameraId| {
            let image = geometry.camera(camera);
            CameraFrame {
                capture_timestamp_ns: capture_timestamps_ns[camera.index()],
                image_offset: self.offsets[camera.index()] as u64,
                width: image.width,
                height: image.height,
                row_stride: image.row_stride,
                pixel_format: image.pixel_format.code(),
            }
        };
        FramePairHeader::new(
            sequence,
            calibration_id,
            [frame(CameraId::Cam120), frame(CameraId::Cam60)],
        )
    }
}

/// A [`SensorGeometry`] cannot be published.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SensorGeometryError {
    /// A header of this geometry would fail the daemon's validation (zero or oversized
    /// dimensions, odd NV12 dimensions, a stride shorter than a row).
    #[error("frames of this geometry would be rejected: {0}")]
    Invalid(FrameValidationError),
    /// The frame pair does not fit the address space.
    #[error("a frame pair of this geometry does not fit in memory")]
    TooLarge,
}

/// Creating a [`SensorClient`] failed.
#[derive(Debug, thiserror::Error)]
pub enum SensorClientCreateError {
    /// The geometry cannot be published.
    #[error(transparent)]
    Geometry(#[from] SensorGeometryError),
    /// Opening the frames services failed.
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
}

/// Publishing a frame pair failed; the pair was not sent unless the variant says so.
#[derive(Debug, thiserror::Error)]
pub enum FramePairPublishError {
    /// No sample could be loaned (the publisher's samples are all in use).
    #[error("loaning a frame pair sample failed: {0:?}")]
    Loan(LoanError),
    /// The fill closure returned an error; nothing was sent.
    #[error("filling the frame pair failed: {0}")]
    Fill(Box<dyn std::error::Error + Send + Sync>),
    /// The fill closure returned without writing every row of an image; nothing was sent.
    #[error("the {camera} image has {rows_written} of its {rows} rows written")]
    ImageIncomplete {
        /// The camera whose image is incomplete.
        camera: CameraId,
        /// Rows written.
        rows_written: usize,
        /// Rows the image stores.
        rows: usize,
    },
    /// A slice given to [`SensorClient::publish_slices`] has the wrong length.
    #[error(
        "the {camera} image has {len} B, expected {image_len} B (strided) or {packed_len} B (packed)"
    )]
    ImageLength {
        /// The camera whose slice is wrong.
        camera: CameraId,
        /// Bytes given.
        len: usize,
        /// Bytes of the image with the geometry's row stride.
        image_len: usize,
        /// Bytes of the image with packed rows.
        packed_len: usize,
    },
    /// iceoryx2 failed to send the sample.
    #[error("sending the frame pair failed: {0:?}")]
    Send(SendError),
    /// The pair was sent but the frames event could not be notified: the daemon wakes only at
    /// its next poll.
    #[error("frame pair {sequence} was sent, notifying the frames event failed: {source:?}")]
    Notify {
        /// The sequence of the pair that was sent.
        sequence: u64,
        /// iceoryx2's reason.
        source: NotifierNotifyError,
    },
}

/// Writing an image through an [`ImageWriter`] failed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ImageWriteError {
    /// Every row of the image is already written.
    #[error("the {camera} image already has all its {rows} rows")]
    ImageFull {
        /// The camera.
        camera: CameraId,
        /// Rows the image stores.
        rows: usize,
    },
    /// A row is shorter than its pixels or longer than the row stride.
    #[error("a {camera} row of {len} B is not between {row_len} B and the {row_stride} B stride")]
    RowLength {
        /// The camera.
        camera: CameraId,
        /// Bytes given.
        len: usize,
        /// Bytes of pixel data per row.
        row_len: usize,
        /// Bytes between rows.
        row_stride: usize,
    },
    /// A whole image has the wrong length or rows were already written.
    #[error(
        "a whole {camera} image must have {image_len} B (strided) or {packed_len} B (packed) and go into an empty image; got {len} B"
    )]
    ImageLength {
        /// The camera.
        camera: CameraId,
        /// Bytes given.
        len: usize,
        /// Bytes of the image with the geometry's row stride.
        image_len: usize,
        /// Bytes of the image with packed rows.
        packed_len: usize,
    },
}

/// Fills one camera's image in a loaned sample, top row first. Every byte it hands on is
/// written, so a completely written image is initialized memory.
#[derive(Debug)]
pub struct ImageWriter<'a> {
    camera: CameraId,
    geometry: ImageGeometry,
    bytes: &'a mut [MaybeUninit<u8>],
    /// Bytes from the start that are written; always a multiple of the row stride.
    written: usize,
    capture_timestamp_ns: Option<u64>,
}

impl<'a> ImageWriter<'a> {
    fn new(camera: CameraId, geometry: ImageGeometry, bytes: &'a mut [MaybeUninit<u8>]) -> Self {
        debug_assert_eq!(bytes.len(), geometry.image_len());
        ImageWriter {
            camera,
            geometry,
            bytes,
            written: 0,
            capture_timestamp_ns: None,
        }
    }

    /// The camera this image belongs to.
    pub fn camera(&self) -> CameraId {
        self.camera
    }

    /// The image's geometry.
    pub fn geometry(&self) -> &ImageGeometry {
        &self.geometry
    }

    /// Rows written so far.
    pub fn rows_written(&self) -> usize {
        self.written / self.geometry.row_stride as usize
    }

    /// Whether every stored row is written.
    pub fn is_complete(&self) -> bool {
        self.written == self.bytes.len()
    }

    /// Sets the capture time (ns of `CLOCK_MONOTONIC`); without it, the time of the loan is used.
    pub fn set_capture_timestamp_ns(&mut self, capture_timestamp_ns: u64) {
        self.capture_timestamp_ns = Some(capture_timestamp_ns);
    }

    /// The next unwritten row, or an error if the image is full.
    fn next_row(&mut self) -> Result<&mut [MaybeUninit<u8>], ImageWriteError> {
        if self.is_complete() {
            return Err(ImageWriteError::ImageFull {
                camera: self.camera,
                rows: self.geometry.stored_rows(),
            });
        }
        let stride = self.geometry.row_stride as usize;
        let row = &mut self.bytes[self.written..self.written + stride];
        self.written += stride;
        Ok(row)
    }

    /// Writes the next row from `row`: at least [`ImageGeometry::row_len`] and at most
    /// `row_stride` bytes; the rest of the stride is zeroed.
    pub fn write_row(&mut self, row: &[u8]) -> Result<(), ImageWriteError> {
        let (row_len, row_stride) = (self.geometry.row_len(), self.geometry.row_stride as usize);
        if row.len() < row_len || row.len() > row_stride {
            return Err(ImageWriteError::RowLength {
                camera: self.camera,
                len: row.len(),
                row_len,
                row_stride,
            });
        }
        let target = self.next_row()?;
        let (pixels, padding) = target.split_at_mut(row.len());
        copy_into(pixels, row);
        fill_zero(padding);
        Ok(())
    }

    /// Writes the next row's `row_stride` bytes from `byte(i)`, `i` counting from the row start.
    pub fn write_row_from_fn(
        &mut self,
        mut byte: impl FnMut(usize) -> u8,
    ) -> Result<(), ImageWriteError> {
        let target = self.next_row()?;
        for (i, slot) in target.iter_mut().enumerate() {
            slot.write(byte(i));
        }
        Ok(())
    }

    /// Writes the whole image from `image`: either [`ImageGeometry::image_len`] bytes (rows at
    /// the geometry's stride) or [`ImageGeometry::packed_len`] bytes (rows packed). No row may be
    /// written yet.
    pub fn write_image(&mut self, image: &[u8]) -> Result<(), ImageWriteError> {
        let (image_len, packed_len) = (self.geometry.image_len(), self.geometry.packed_len());
        if self.written != 0 || (image.len() != image_len && image.len() != packed_len) {
            return Err(ImageWriteError::ImageLength {
                camera: self.camera,
                len: image.len(),
                image_len,
                packed_len,
            });
        }
        if image.len() == image_len {
            copy_into(self.bytes, image);
            self.written = image_len;
            return Ok(());
        }
        for row in image.chunks_exact(self.geometry.row_len()) {
            self.write_row(row)?;
        }
        Ok(())
    }
}

/// Both images of a loaned frame pair, handed to the closure of [`SensorClient::publish_with`].
#[derive(Debug)]
pub struct FramePairWriter<'a> {
    sequence: u64,
    cam120: ImageWriter<'a>,
    cam60: ImageWriter<'a>,
}

impl<'a> FramePairWriter<'a> {
    /// The sequence number this pair will be sent with.
    pub fn sequence(&self) -> u64 {
        self.sequence
    }

    /// The writer of `camera`'s image.
    pub fn image(&mut self, camera: CameraId) -> &mut ImageWriter<'a> {
        match camera {
            CameraId::Cam120 => &mut self.cam120,
            CameraId::Cam60 => &mut self.cam60,
        }
    }

    /// Both writers at once (CAM-120, CAM-60), e.g. to fill them row by row together.
    pub fn images(&mut self) -> (&mut ImageWriter<'a>, &mut ImageWriter<'a>) {
        (&mut self.cam120, &mut self.cam60)
    }
}

/// What [`SensorClient::publish_with`] sent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PublishedPair {
    /// The pair's sequence number.
    pub sequence: u64,
    /// The capture timestamps written into the header (CAM-120, CAM-60).
    pub capture_timestamps_ns: [u64; 2],
    /// Subscribers the sample was delivered to; `0` when no daemon is listening.
    pub delivered_to: usize,
}

/// A sensor driver's connection to the frames service: loans a frame-pair sample, lets the
/// driver write both images in place, fills the header, sends, and wakes the daemon.
///
/// Sequence numbers start at 1 and grow by one per sent pair. Ports are not `Send`: create and
/// use the client on one thread.
#[derive(Debug)]
pub struct SensorClient {
    geometry: SensorGeometry,
    layout: PayloadLayout,
    next_sequence: u64,
    publisher: Publisher<ipc::Service, [u8], FramePairHeader>,
    notifier: Notifier<ipc::Service>,
    node: Node<ipc::Service>,
}

impl SensorClient {
    /// Opens (or creates) `semshare/<rig>/frames` and its event with the contract's settings,
    /// under the shared-memory prefix `prefix`, and a publisher sized for `geometry`'s pairs.
    pub fn new(
        prefix: &str,
        rig: &RigName,
        geometry: SensorGeometry,
    ) -> Result<SensorClient, SensorClientCreateError> {
        let layout = geometry.layout()?;
        let node = create_node(prefix, "semshare-sensor")?;
        let frames_name = frames_service_name(rig);
        let settings = FRAMES_SERVICE;
        let frames = open_pub_sub_slice::<u8, FramePairHeader>(&node, &frames_name, &settings)
            .map_err(IpcSetupError::from)?;
        let publisher = frames
            .publisher_builder()
            .initial_max_slice_len(layout.payload_len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(settings.publisher_max_loaned_samples)
            .create()
            .map_err(|source| IpcSetupError::Publisher {
                service: frames_name.clone(),
                source,
            })?;

        let event_name = frames_event_service_name(rig);
        let event = open_event(&node, &event_name, &FRAMES_EVENT).map_err(IpcSetupError::from)?;
        let notifier = event
            .notifier_builder()
            .default_event_id(EventId::new(WakeEvent::FramePairPublished.id()))
            .create()
            .map_err(|source| IpcSetupError::Notifier {
                service: event_name.clone(),
                source,
            })?;
        Ok(SensorClient {
            geometry,
            layout,
            next_sequence: 1,
            publisher,
            notifier,
            node,
        })
    }

    /// The geometry every published pair has.
    pub fn geometry(&self) -> &SensorGeometry {
        &self.geometry
    }

    /// Bytes of every frame pair payload.
    pub fn payload_len(&self) -> usize {
        self.layout.payload_len
    }

    /// The sequence number the next published pair gets.
    pub fn next_sequence(&self) -> u64 {
        self.next_sequence
    }

    /// Makes `sequence` the number of the next published pair (then +1 per pair): a driver
    /// that restarts continues its counter, so the daemon and planners see no pair number twice.
    /// Counting backwards is allowed; a daemon treats a lower number as a new stream.
    pub fn set_next_sequence(&mut self, sequence: u64) {
        self.next_sequence = sequence;
    }

    /// The iceoryx2 node. It is created with iceoryx2's signal handling disabled, so its
    /// `wait` does not report SIGINT/SIGTERM: pace with [`crate::sleep_until`], which does.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// Loans a frame-pair sample, lets `fill` write both images in place (every row of both
    /// images must be written), fills the header (next sequence, capture timestamps — the loan
    /// time unless `fill` set them —, formats, strides, offsets), sends and notifies the
    /// frames event. Nothing is sent when `fill` fails or leaves an image incomplete.
    pub fn publish_with<E>(
        &mut self,
        fill: impl FnOnce(&mut FramePairWriter<'_>) -> Result<(), E>,
    ) -> Result<PublishedPair, FramePairPublishError>
    where
        E: Into<Box<dyn std::error::Error + Send + Sync>>,
    {
        let loan_timestamp_ns = monotonic_now_ns();
        let sequence = self.next_sequence;
        let layout = self.layout;
        let mut sample = self
            .publisher
            .loan_slice_uninit(layout.payload_len)
            .map_err(FramePairPublishError::Loan)?;

        // The payload is tiled as [CAM-120 image][alignment gap][CAM-60 image].
        let capture_timestamps_ns = {
            let payload = sample.payload_mut();
            let (cam120_bytes, rest) = payload.split_at_mut(layout.lengths[0]);
            let (gap, cam60_bytes) = rest.split_at_mut(layout.offsets[1] - layout.lengths[0]);
            debug_assert_eq!(cam60_bytes.len(), layout.lengths[1]);
            fill_zero(gap);
            let mut writer = FramePairWriter {
                sequence,
                cam120: ImageWriter::new(CameraId::Cam120, self.geometry.cameras[0], cam120_bytes),
                cam60: ImageWriter::new(CameraId::Cam60, self.geometry.cameras[1], cam60_bytes),
            };
            fill(&mut writer).map_err(|error| FramePairPublishError::Fill(error.into()))?;
            for image in [&writer.cam120, &writer.cam60] {
                if !image.is_complete() {
                    return Err(FramePairPublishError::ImageIncomplete {
                        camera: image.camera,
                        rows_written: image.rows_written(),
                        rows: image.geometry.stored_rows(),
                    });
                }
            }
            [&writer.cam120, &writer.cam60]
                .map(|image| image.capture_timestamp_ns.unwrap_or(loan_timestamp_ns))
        };
        *sample.user_header_mut() = layout.header(
            sequence,
            self.geometry.calibration_id,
            &self.geometry,
            capture_timestamps_ns,
        );
        // SAFETY: the payload is exactly the CAM-120 image, the gap and the CAM-60 image (split
        // above); the gap was zero-filled and both images were checked complete, and an
        // `ImageWriter` counts as written only bytes it wrote.
        let sample = unsafe { sample.assume_init() };
        let delivered_to = sample.send().map_err(FramePairPublishError::Send)?;
        self.next_sequence += 1;
        self.notifier
            .notify()
            .map_err(|source| FramePairPublishError::Notify { sequence, source })?;
        Ok(PublishedPair {
            sequence,
            capture_timestamps_ns,
            delivered_to,
        })
    }

    /// Publishes a pair copied from `cam120` and `cam60`, each either strided
    /// ([`ImageGeometry::image_len`]) or packed ([`ImageGeometry::packed_len`]), with the given
    /// capture timestamps (CAM-120, CAM-60) or the time of the call.
    pub fn publish_slices(
        &mut self,
        cam120: &[u8],
        cam60: &[u8],
        capture_timestamps_ns: Option<[u64; 2]>,
    ) -> Result<PublishedPair, FramePairPublishError> {
        for (camera, image) in [(CameraId::Cam120, cam120), (CameraId::Cam60, cam60)] {
            let geometry = self.geometry.camera(camera);
            let (image_len, packed_len) = (geometry.image_len(), geometry.packed_len());
            if image.len() != image_len && image.len() != packed_len {
                return Err(FramePairPublishError::ImageLength {
                    camera,
                    len: image.len(),
                    image_len,
                    packed_len,
                });
            }
        }
        self.publish_with(|pair| {
            let (cam120_writer, cam60_writer) = pair.images();
            cam120_writer.write_image(cam120)?;
            cam60_writer.write_image(cam60)?;
            if let Some([cam120_ns, cam60_ns]) = capture_timestamps_ns {
                cam120_writer.set_capture_timestamp_ns(cam120_ns);
                cam60_writer.set_capture_timestamp_ns(cam60_ns);
            }
            Ok::<(), ImageWriteError>(())
        })
    }
}

/// Writes `source` into `target` (of equal length).
fn copy_into(target: &mut [MaybeUninit<u8>], source: &[u8]) {
    debug_assert_eq!(target.len(), source.len());
    for (slot, &byte) in target.iter_mut().zip(source) {
        slot.write(byte);
    }
}

/// Writes zero into every byte of `target`.
fn fill_zero(target: &mut [MaybeUninit<u8>]) {
    for slot in target {
        slot.write(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_aligns_cam60_and_validates() {
        let geometry = SensorGeometry::rgb((5, 3), (4, 2));
        let layout = geometry.layout().unwrap();
        assert_eq!(layout.lengths, [45, 24]);
        assert_eq!(layout.offsets, [0, 64]);
        assert_eq!(layout.payload_len, 88);

        let empty = SensorGeometry::rgb((0, 3), (4, 2));
        assert!(matches!(
            empty.layout(),
            Err(SensorGeometryError::Invalid(
                FrameValidationError::EmptyImage { .. }
            ))
        ));
        let mut short_stride = SensorGeometry::rgb((4, 4), (4, 2));
        short_stride.cameras[0].row_stride = 11;
        assert!(matches!(
            short_stride.layout(),
            Err(SensorGeometryError::Invalid(
                FrameValidationError::StrideTooSmall { .. }
            ))
        ));
        let odd_nv12 = SensorGeometry::new(
            ImageGeometry::packed(5, 4, PixelFormat::Nv12),
            ImageGeometry::rgb(4, 2),
        );
        assert!(odd_nv12.layout().is_err());
    }

    #[test]
    fn image_writer_pads_rows_and_refuses_overflow() {
        let mut geometry = ImageGeometry::rgb(2, 2);
        geometry.row_stride = 8;
        let mut bytes = [MaybeUninit::new(0xAA); 16];
        let mut writer = ImageWriter::new(CameraId::Cam60, geometry, &mut bytes);
        assert!(matches!(
            writer.write_row(&[1; 5]),
            Err(ImageWriteError::RowLength { len: 5, .. })
        ));
        writer.write_row(&[1; 6]).unwrap();
        writer.write_row_from_fn(|i| i as u8).unwrap();
        assert!(writer.is_complete());
        assert!(matches!(
            writer.write_row(&[1; 6]),
            Err(ImageWriteError::ImageFull { rows: 2, .. })
        ));
    }

    #[test]
    fn packed_images_are_spread_to_the_stride() {
        let mut geometry = ImageGeometry::rgb(1, 2);
        geometry.row_stride = 4;
        let mut bytes = [MaybeUninit::new(9); 8];
        let mut writer = ImageWriter::new(CameraId::Cam120, geometry, &mut bytes);
        assert!(writer.write_image(&[1; 5]).is_err());
        writer.write_image(&[1, 2, 3, 4, 5, 6]).unwrap();
        assert!(writer.is_complete());
    }
}
