//! Model hot reload: `SIGHUP` and the control service's request swap in the weights named in
//! the config between two pairs, while pairs keep coming; a file that does not load, or one of
//! another mode, is refused and the model before keeps serving.

use iceoryx2::prelude::*;
use semshare_proto::{
    CONTROL_EVENT, CameraId, LabelMapHeader, RigName, WakeEvent, control_service_name,
};

use crate::serve_support::*;

/// The fixture's tensors under a header padded with spaces (as safetensors allows): another
/// file, so another `model_id`, with the same weights, so the same labels.
fn padded_copy(weights: &[u8]) -> Vec<u8> {
    let len = u64::from_le_bytes(weights[..8].try_into().unwrap()) as usize;
    let mut header = weights[8..8 + len].to_vec();
    header.extend_from_slice(b"        ");
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&header);
    bytes.extend_from_slice(&weights[8 + len..]);
    bytes
}

#[test]
fn a_reload_swaps_the_model_between_pairs_and_a_file_that_does_not_fit_keeps_it() {
    let prefix = unique_prefix("reload");
    let rig_name = "reload";
    let dir = std::env::temp_dir().join(format!("{prefix}weights"));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = dir.join("model.safetensors");
    let original = std::fs::read(fixture_weights()).unwrap();
    std::fs::write(&weights, &original).unwrap();
    let text = config_text(&prefix, rig_name, 5000)
        .replace(&format!("{:?}", fixture_weights()), &format!("{weights:?}"));
    let daemon = DaemonProcess::start_with_config(&prefix, &text);

    let rig = RigName::new(rig_name).unwrap();
    let node = node(&prefix);
    let monitor = Monitor::new(&node, &rig);
    let planner = Planner::new(&node, &rig);
    let mut rng = Rng(0x7e10ad);
    let (header, payload) = valid_pair(1, &mut rng);
    let sensor = Sensor::new(&node, &rig, payload.len());
    // Every pair carries the same images: the labels must not change with the file.
    let serve = |sequence: u64| -> [(LabelMapHeader, Vec<u8>); 2] {
        let mut header = header;
        header.sequence = sequence;
        sensor.publish(header, &payload);
        CameraId::ALL.map(|camera| planner.receive(camera, sequence))
    };
    let first = monitor.heartbeat_where(|_| true);
    let id_a = first.model_id;
    assert_ne!(id_a, 0, "the heartbeat names the model");
    let reference = serve(1);
    for (header, _) in &reference {
        assert_eq!(header.model_id, id_a);
    }

    // SIGHUP with the file replaced, while pairs keep coming: each gets both maps, from the
    // old model until the swap, from the new one after it, never mixed within a pair.
    std::fs::write(&weights, padded_copy(&original)).unwrap();
    daemon.signal("HUP");
    let mut sequence = 1;
    let id_b = loop {
        sequence += 1;
        let maps = serve(sequence);
        for (camera, (_, labels)) in CameraId::ALL.into_iter().zip(&maps) {
            assert_eq!(
                labels,
                &reference[camera.index()].1,
                "{camera} labels of pair {sequence} changed"
            );
        }
        let id = maps[0].0.model_id;
        assert_eq!(maps[1].0.model_id, id, "pair {sequence}: two models");
        if id != id_a {
            break id;
        }
        assert!(sequence < 2000, "the reload never swapped the model in");
    };
    // Every pair sent was processed: none lost to the swap.
    let heartbeat = monitor.heartbeat_where(|h| h.reloads >= 1 && h.frames_processed >= sequence);
    assert_eq!((heartbeat.reloads, heartbeat.reload_failures), (1, 0));
    assert_eq!(heartbeat.model_id, id_b);
    assert_eq!(heartbeat.frames_received, sequence);
    assert_eq!(heartbeat.frames_failed, 0);
    assert_eq!(heartbeat.frames_dropped_stale, 0);

    // A broken file, asked for over the control service: refused, the model stays.
    std::fs::write(&weights, b"not a safetensors file").unwrap();
    let name = control_service_name(&rig);
    let notifier = event_service(&node, &name, CONTROL_EVENT)
        .notifier_builder()
        .create()
        .unwrap();
    notifier
        .notify_with_custom_event_id(EventId::new(WakeEvent::ReloadRequested.id()))
        .unwrap();
    let heartbeat = monitor.heartbeat_where(|h| h.reload_failures >= 1);
    assert_eq!((heartbeat.reloads, heartbeat.reload_failures), (1, 1));
    assert_eq!(heartbeat.model_id, id_b);
    let refusal = daemon.wait_for_line("reload refused");
    assert!(refusal.contains("model.safetensors"), "{refusal}");
    sequence += 1;
    for (header, labels) in serve(sequence) {
        assert_eq!(header.model_id, id_b);
        assert_eq!(labels, reference[header.camera_id as usize].1);
    }

    // A dual model file of another mode: refused too.
    std::fs::copy(
        repo_root().join("models/loosely_bottleneck.safetensors"),
        &weights,
    )
    .unwrap();
    daemon.signal("HUP");
    let heartbeat = monitor.heartbeat_where(|h| h.reload_failures >= 2);
    assert_eq!(heartbeat.model_id, id_b);
    let refusal = daemon.wait_for_line("reload refused");
    assert!(refusal.contains("keeps its mode"), "{refusal}");
    sequence += 1;
    assert_eq!(serve(sequence)[0].0.model_id, id_b);

    drop(daemon);
    let _ = std::fs::remove_dir_all(&dir);
}
