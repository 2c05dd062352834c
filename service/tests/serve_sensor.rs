//! A silent sensor is reported in the heartbeat; a sensor that goes away and a new one that comes
//! back are served without restarting the daemon.

mod serve_support;

use semshare_proto::{CameraId, RigName};
use serve_support::*;

#[test]
fn a_silent_sensor_is_reported_and_a_replaced_sensor_is_served() {
    let prefix = unique_prefix("sensor");
    let rig_name = "sensor";
    let daemon = DaemonProcess::start(&prefix, rig_name, 200);
    let rig = RigName::new(rig_name).unwrap();
    let node = node(&prefix);
    let monitor = Monitor::new(&node, &rig);
    let planner = Planner::new(&node, &rig);
    monitor.heartbeat_where(|heartbeat| heartbeat.sensor_silent == 1);
    daemon.wait_for_line("sensor silent");

    let mut rng = Rng(11);
    for generation in 1..=2u64 {
        // Each sensor has its own node; dropping it mid-stream is a sensor going away.
        let sensor_node = serve_support::node(&prefix);
        let (header, payload) = valid_pair(generation, &mut rng);
        let sensor = Sensor::new(&sensor_node, &rig, payload.len());
        sensor.publish(header, &payload);
        for camera in CameraId::ALL {
            planner.receive(camera, generation);
        }
        drop((sensor, sensor_node));
    }
    monitor.heartbeat_where(|heartbeat| heartbeat.frames_processed == 2);
    drop((planner, monitor, node));
    drop(daemon);
}
