//! A silent sensor is reported in the heartbeat; a sensor that goes away and a new one that comes
//! back are served without restarting the daemon; every `ipc.wait` strategy serves every pair.

use crate::serve_support::*;
use semshare_proto::{CameraId, RigName};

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
        let sensor_node = crate::serve_support::node(&prefix);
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

/// `ipc.wait`: with every strategy the daemon serves every pair of a closed loop and of a paced
/// stream (whose period the predictive strategy learns), and logs its IPC thread's CPU time.
#[test]
fn every_ipc_wait_strategy_serves_every_pair() {
    for strategy in semshare_proto::WaitStrategy::ALL {
        let name = strategy.name();
        let prefix = unique_prefix(&format!("wait_{name}"));
        let rig_name = format!("wait-{name}");
        let config = config_text(&prefix, &rig_name, 5000)
            .replace("[ipc]\n", &format!("[ipc]\nwait = \"{name}\"\n"));
        let mut daemon = DaemonProcess::start_with_config(&prefix, &config);
        let rig = RigName::new(&rig_name).unwrap();
        let node = node(&prefix);
        let planner = Planner::new(&node, &rig);
        let mut rng = Rng(23);
        let (_, first) = valid_pair(1, &mut rng);
        let sensor = Sensor::new(&node, &rig, first.len());
        for sequence in 1..=12u64 {
            let (header, payload) = valid_pair(sequence, &mut rng);
            sensor.publish(header, &payload);
            for camera in CameraId::ALL {
                let (header, _) = planner.receive(camera, sequence);
                assert_eq!(header.sequence, sequence, "{name}: {camera}");
            }
            if sequence > 6 {
                // Paced: the second half arrives every 20 ms after the labels.
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
        }
        drop((sensor, planner, node));
        daemon.signal("TERM");
        let cpu = daemon.wait_for_line("IPC thread CPU time");
        assert!(cpu.contains(&format!("wait=\"{name}\"")), "{cpu}");
        assert!(cpu.contains("pairs_received=12"), "{name}: {cpu}");
        assert!(daemon.wait().success(), "{name}");
    }
}
