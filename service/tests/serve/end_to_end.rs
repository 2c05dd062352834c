//! End to end: a frame pair published into shared memory comes back as two label maps equal,
//! byte for byte, to what the segmentation network computes in-process on the same images, in
//! every pixel format.

use crate::serve_support::*;
use semshare_proto::color::rgb_to_ycbcr;
use semshare_proto::{
    CLASS_TABLE_ID, CameraFrame, CameraId, FramePairHeader, InferenceMode, LABEL_MAP_MAGIC,
    PixelFormat, RigLimits, RigName,
};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{CameraImage, Isa, Rgb8Image};
use semshare_service::model::LrasppMobileNetV3;
use semshare_service::pipeline::model_id;

#[test]
fn label_maps_equal_the_in_process_network_byte_for_byte() {
    let prefix = unique_prefix("e2e");
    let rig_name = "e2e";
    let daemon = DaemonProcess::start(&prefix, rig_name, 5_000);
    let rig = RigName::new(rig_name).unwrap();
    let node = node(&prefix);
    let planner = Planner::new(&node, &rig);
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let (_, probe) = valid_pair(0, &mut rng);
    let sensor = Sensor::new(&node, &rig, probe.len());

    let file = WeightFile::open(fixture_weights()).unwrap();
    let model = LrasppMobileNetV3::from_file(&file).unwrap();
    let isa = Isa::from_env().unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let limits = RigLimits::new(CAM120, CAM60);

    for sequence in 1..=3u64 {
        let (header, payload) = valid_pair(sequence, &mut rng);
        sensor.publish(header, &payload);
        let pair = header.validate(payload.len(), &limits).unwrap();
        for camera in CameraId::ALL {
            let (labels_header, labels) = planner.receive(camera, sequence);
            let geometry = labels_header.validate(labels.len()).unwrap();
            assert_eq!(geometry.camera, camera);
            assert_eq!(geometry.mode, InferenceMode::Baseline);
            assert_eq!(labels_header.magic, LABEL_MAP_MAGIC);
            assert_eq!(labels_header.class_table_id, CLASS_TABLE_ID);
            assert_eq!(labels_header.model_id, model_id(file.bytes()));
            let image = pair.image(camera);
            assert_eq!(
                labels_header.capture_timestamp_ns,
                image.capture_timestamp_ns()
            );
            assert!(labels_header.receive_timestamp_ns >= labels_header.capture_timestamp_ns);
            assert!(
                labels_header.inference_start_timestamp_ns >= labels_header.receive_timestamp_ns
            );
            assert!(
                labels_header.publish_timestamp_ns >= labels_header.inference_start_timestamp_ns
            );

            let (width, height) = (image.width(), image.height());
            let view =
                Rgb8Image::new(image.bytes(&payload), width, height, image.row_stride()).unwrap();
            let mut ws = model.workspace(height, width);
            let mut expected = vec![0u8; width * height];
            pool.install(|| model.segment(isa, view, &mut ws, &mut expected, width))
                .unwrap();
            assert_eq!(labels.len(), expected.len());
            assert!(
                labels == expected,
                "{camera} labels of pair {sequence} differ from the in-process network"
            );
        }
    }
    drop((sensor, planner, node));
    drop(daemon);
}

/// `rgb` (packed, `width × height`) in `format` with `padding` bytes after each row: the image
/// bytes and the row stride. NV12 takes each 2×2 block's chroma from its top-left pixel.
fn encode(
    rgb: &[u8],
    (width, height): (u32, u32),
    format: PixelFormat,
    padding: usize,
) -> (Vec<u8>, usize) {
    let (width, height) = (width as usize, height as usize);
    let pixel = |x: usize, y: usize| {
        let i = 3 * (y * width + x);
        [rgb[i], rgb[i + 1], rgb[i + 2]]
    };
    let stride = format.min_row_stride(width as u32) as usize + padding;
    let mut image = vec![0u8; format.stored_rows(height as u32) as usize * stride];
    for y in 0..height {
        for x in 0..width {
            let [r, g, b] = pixel(x, y);
            match format {
                PixelFormat::Rgb8 => image[y * stride + 3 * x..][..3].copy_from_slice(&[r, g, b]),
                PixelFormat::Bgr8 => image[y * stride + 3 * x..][..3].copy_from_slice(&[b, g, r]),
                PixelFormat::Nv12 => {
                    let [luma, cb, cr] = rgb_to_ycbcr([r, g, b]);
                    image[y * stride + x] = luma;
                    if x.is_multiple_of(2) && y.is_multiple_of(2) {
                        let chroma = (height + y / 2) * stride + x;
                        image[chroma..chroma + 2].copy_from_slice(&[cb, cr]);
                    }
                }
            }
        }
    }
    (image, stride)
}

/// One camera's image of a test pair: format, bytes, stride.
struct EncodedImage {
    format: PixelFormat,
    bytes: Vec<u8>,
    stride: usize,
}

/// A pair of `images` (CAM-120 at 0, CAM-60 at the next 64-byte boundary).
fn pair_of(sequence: u64, images: [&EncodedImage; 2]) -> (FramePairHeader, Vec<u8>) {
    let offset60 = images[0].bytes.len().div_ceil(64) * 64;
    let mut payload = vec![0u8; offset60 + images[1].bytes.len()];
    payload[..images[0].bytes.len()].copy_from_slice(&images[0].bytes);
    payload[offset60..].copy_from_slice(&images[1].bytes);
    let frame = |image: &EncodedImage, (width, height): (u32, u32), offset: usize| CameraFrame {
        capture_timestamp_ns: semshare_proto::monotonic_now_ns(),
        image_offset: offset as u64,
        width,
        height,
        row_stride: image.stride as u32,
        pixel_format: image.format.code(),
    };
    let header = FramePairHeader::new(
        sequence,
        0,
        [
            frame(images[0], CAM120, 0),
            frame(images[1], CAM60, offset60),
        ],
    );
    (header, payload)
}

#[test]
fn rgb8_bgr8_and_nv12_pairs_are_served_in_place() {
    let prefix = unique_prefix("e2e_formats");
    let rig_name = "e2e_formats";
    let daemon = DaemonProcess::start(&prefix, rig_name, 5_000);
    let rig = RigName::new(rig_name).unwrap();
    let node = node(&prefix);
    let planner = Planner::new(&node, &rig);
    let mut rng = Rng(0x6a09_e667_f3bc_c908);
    let sizes = [CAM120, CAM60];
    let rgb = sizes.map(|(width, height)| rng.bytes(3 * (width * height) as usize));
    // Rows padded by 5 bytes: strides that are no multiple of the pixel size.
    let encoded = |format: PixelFormat| {
        [0, 1].map(|c| {
            let (bytes, stride) = encode(&rgb[c], sizes[c], format, 5);
            EncodedImage {
                format,
                bytes,
                stride,
            }
        })
    };
    let [rgb8, bgr8, nv12] = PixelFormat::ALL.map(encoded);
    let largest = pair_of(0, [&rgb8[0], &rgb8[1]]).1.len();
    let sensor = Sensor::new(&node, &rig, largest);

    let served = |sequence: u64, images: [&EncodedImage; 2]| {
        let (header, payload) = pair_of(sequence, images);
        sensor.publish(header, &payload);
        CameraId::ALL.map(|camera| planner.receive(camera, sequence).1)
    };
    let from_rgb8 = served(1, [&rgb8[0], &rgb8[1]]);
    let from_bgr8 = served(2, [&bgr8[0], &bgr8[1]]);
    let from_nv12 = served(3, [&nv12[0], &nv12[1]]);
    // Each camera converts its own format.
    let mixed = served(4, [&nv12[0], &bgr8[1]]);

    let file = WeightFile::open(fixture_weights()).unwrap();
    let model = LrasppMobileNetV3::from_file(&file).unwrap();
    let isa = Isa::from_env().unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let in_process = |camera: CameraId, image: &EncodedImage| {
        let (width, height) = sizes[camera.index()];
        let (width, height) = (width as usize, height as usize);
        let view =
            CameraImage::new(image.format, &image.bytes, width, height, image.stride).unwrap();
        let mut ws = model.workspace(height, width);
        let mut labels = vec![0u8; width * height];
        pool.install(|| model.segment(isa, view, &mut ws, &mut labels, width))
            .unwrap();
        labels
    };
    for camera in CameraId::ALL {
        let c = camera.index();
        assert!(
            from_bgr8[c] == from_rgb8[c],
            "{camera}: BGR8 labels differ from the RGB8 labels of the same image"
        );
        assert!(
            from_rgb8[c] == in_process(camera, &rgb8[c]),
            "{camera} RGB8"
        );
        assert!(
            from_nv12[c] == in_process(camera, &nv12[c]),
            "{camera}: NV12 labels differ from the in-process network on the same bytes"
        );
    }
    assert!(mixed[0] == from_nv12[0] && mixed[1] == from_bgr8[1]);
    drop((sensor, planner, node));
    drop(daemon);
}
