//! Every `threads.schedule` (the shared pool by default, per-branch pools, serial) serves the
//! same label maps.

use std::collections::BTreeMap;
use std::time::Duration;

use semshare_system_tests::{
    Daemon, DaemonConfig, ReceivedPair, SensorOptions, ShmPrefix, start_planner, start_sensor,
};

/// Pairs 1..=12 sent (slowly, so that few are superseded), the label hashes the planner got.
fn labels_served(schedule: &str) -> BTreeMap<u64, ReceivedPair> {
    let prefix = ShmPrefix::new(&format!("schedule_{schedule}"));
    let rig = format!("schedule-{schedule}");
    let mut config = DaemonConfig::new(&rig);
    config.extra_toml = format!("[threads]\nschedule = \"{schedule}\"\n");
    let mut daemon = Daemon::spawn(&prefix, &config);
    let ready = daemon.process.wait_for_log(" ready");
    assert!(ready.contains(&format!("schedule={schedule:?}")), "{ready}");
    let planner = start_planner(&prefix, &rig);
    let sensor_options = SensorOptions {
        period: Duration::from_millis(60),
        hold_loan_at: Some(13),
        ..SensorOptions::default()
    };
    let sensor = start_sensor(&prefix, &rig, &sensor_options);
    sensor.wait_for_event("holding", |_| Some(()));
    let mut received = BTreeMap::new();
    semshare_system_tests::wait_for_pair(&planner, |pair| {
        received.insert(pair.sequence, pair.clone());
        pair.sequence == 12
    });
    drop((sensor, planner));
    daemon.process.signal("TERM");
    assert_eq!(daemon.process.wait_exit().code(), Some(0));
    received
}

#[test]
fn every_schedule_serves_the_same_labels() {
    let served =
        ["shared", "per-branch", "serial"].map(|schedule| (schedule, labels_served(schedule)));
    let (_, shared) = &served[0];
    for (schedule, labels) in &served[1..] {
        let common: Vec<u64> = shared
            .keys()
            .filter(|sequence| labels.contains_key(sequence))
            .copied()
            .collect();
        assert!(
            common.len() >= 4,
            "too few pairs served by both shared and {schedule}: {common:?}"
        );
        for sequence in common {
            // The labels, not the headers: their timestamps differ from run to run.
            let (a, b) = (&shared[&sequence], &labels[&sequence]);
            assert_eq!(
                (&a.cam120, &a.cam60),
                (&b.cam120, &b.cam60),
                "{schedule}: pair {sequence}"
            );
        }
    }
    let distinct: std::collections::BTreeSet<&str> =
        shared.values().map(|pair| pair.cam120.as_str()).collect();
    assert!(distinct.len() > 1, "every pair got the same CAM-120 labels");
}
