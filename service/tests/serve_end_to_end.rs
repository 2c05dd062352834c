//! End to end: a frame pair published into shared memory comes back as two label maps equal,
//! byte for byte, to what the segmentation network computes in-process on the same images.

mod serve_support;

use semshare_proto::{
    CLASS_TABLE_ID, CameraId, InferenceMode, LABEL_MAP_MAGIC, RigLimits, RigName,
};
use semshare_service::engine::weights::WeightFile;
use semshare_service::engine::{Isa, Rgb8Image};
use semshare_service::model::LrasppMobileNetV3;
use semshare_service::pipeline::model_id;
use serve_support::*;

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
