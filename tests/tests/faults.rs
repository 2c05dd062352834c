//! `kill -9` of the sensor, of a planner and of the daemon: the processes that were not killed
//! go on without a restart, and nobody cleans `/dev/shm` by hand.

use semshare_system_tests::{
    Daemon, DaemonConfig, SensorOptions, ShmPrefix, semshare_bin, semshared_bin, start_planner,
    start_planner_holding, start_sensor, wait_for_pair, wait_for_published,
};

/// The daemon is still serving and stops cleanly: SIGTERM drains it and it exits 0.
fn assert_stops_cleanly(mut daemon: Daemon) {
    assert!(daemon.process.is_running(), "semshared died");
    daemon.process.signal("TERM");
    let status = daemon.process.wait_exit();
    assert_eq!(
        status.code(),
        Some(0),
        "semshared after SIGTERM: {status:?}"
    );
}

#[test]
fn a_sensor_killed_while_it_holds_a_loan_is_reported_silent_and_a_new_sensor_is_served() {
    let prefix = ShmPrefix::new("kill_sensor");
    let rig = "killsensor";
    let daemon = Daemon::start(&prefix, &DaemonConfig::new(rig));
    let planner = start_planner(&prefix, rig);
    let options = SensorOptions {
        hold_loan_at: Some(5),
        ..SensorOptions::default()
    };
    let mut sensor = start_sensor(&prefix, rig, &options);
    // Pair 4 is the last this sensor sends: pair 5 stays loaned until the process dies.
    wait_for_pair(&planner, |pair| pair.sequence == 4);
    sensor.wait_for_event("holding", |value| value["sequence"].as_u64());
    sensor.kill9();
    daemon.process.wait_for_log("sensor silent");

    // The same daemon and planner serve a new sensor process, which numbers its pairs on from
    // the killed one's (pair 5 was never published).
    let options = SensorOptions {
        first_sequence: Some(6),
        ..SensorOptions::default()
    };
    let sensor = start_sensor(&prefix, rig, &options);
    assert_eq!(wait_for_published(&sensor, |_| true), 6);
    wait_for_published(&sensor, |sequence| sequence >= 8);
    let first = wait_for_pair(&planner, |pair| pair.sequence != 4);
    assert!(
        first.sequence >= 6,
        "pair {} after the restart",
        first.sequence
    );
    wait_for_pair(&planner, |pair| pair.sequence >= 8);
    daemon.process.wait_for_log("sensor back");
    drop((sensor, planner));
    assert_stops_cleanly(daemon);
}

#[test]
fn a_planner_killed_while_it_holds_label_maps_does_not_disturb_the_daemon() {
    let prefix = ShmPrefix::new("kill_planner");
    let rig = "killplanner";
    let daemon = Daemon::start(&prefix, &DaemonConfig::new(rig));
    let mut planner = start_planner_holding(&prefix, rig, Some(3));
    let sensor = start_sensor(&prefix, rig, &SensorOptions::default());
    planner.wait_for_event("holding", |value| value["sequence"].as_u64());
    planner.kill9();

    let killed_at = wait_for_published(&sensor, |_| true);
    let planner = start_planner(&prefix, rig);
    // Only pairs sent after the first planner died; several, so the daemon kept going.
    let first = wait_for_pair(&planner, |pair| pair.sequence > killed_at);
    wait_for_pair(&planner, |pair| pair.sequence >= first.sequence + 3);
    drop((sensor, planner));
    assert_stops_cleanly(daemon);
}

#[test]
fn a_restarted_daemon_serves_the_same_sensor_and_planner_processes() {
    let prefix = ShmPrefix::new("kill_daemon");
    let rig = "killdaemon";
    let config = DaemonConfig::new(rig);
    let mut daemon = Daemon::start(&prefix, &config);
    let planner = start_planner(&prefix, rig);
    let sensor = start_sensor(&prefix, rig, &SensorOptions::default());
    wait_for_pair(&planner, |pair| pair.sequence >= 3);
    daemon.process.kill9();

    // The sensor goes on publishing into a service nobody serves.
    let killed_at = wait_for_published(&sensor, |_| true);
    wait_for_published(&sensor, |sequence| sequence >= killed_at + 5);
    let daemon = Daemon::start(&prefix, &config);
    // Labels of pairs sent after the first daemon died come from the second one.
    let first = wait_for_pair(&planner, |pair| pair.sequence > killed_at + 5);
    wait_for_pair(&planner, |pair| pair.sequence >= first.sequence + 3);
    drop((sensor, planner));
    assert_stops_cleanly(daemon);
}

#[test]
fn a_second_daemon_on_the_rig_names_the_first_and_semshare_status_shows_it() {
    let prefix = ShmPrefix::new("second_daemon");
    let rig = "seconddaemon";
    let first = Daemon::start(&prefix, &DaemonConfig::new(rig));

    let mut second = Daemon::spawn(&prefix, &DaemonConfig::new(rig));
    let refusal = second
        .process
        .wait_for_log("another semshared already serves rig");
    assert!(
        refusal.contains(&format!("rig \"{rig}\" on prefix \"{}\"", prefix.as_str()))
            && refusal.contains("semshare status"),
        "{refusal}"
    );
    assert_eq!(
        second.process.wait_exit().code(),
        Some(3),
        "a startup failure"
    );

    let status = |rig: &str| {
        std::process::Command::new(semshare_bin())
            .args(["status", "--prefix", prefix.as_str(), "--rig", rig])
            .args(["--timeout", "3"])
            .output()
            .expect("semshare runs")
    };
    let shown = status(rig);
    let text = String::from_utf8_lossy(&shown.stdout);
    assert!(shown.status.success(), "{shown:?}");
    assert!(
        text.contains("mode baseline")
            && text
                .contains("pairs received 0 = processed 0 + rejected 0 + failed 0 + in flight 0"),
        "{text}"
    );
    let nobody = status("nodaemon");
    assert_eq!(nobody.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&nobody.stderr).contains("no daemon serves rig \"nodaemon\""),
        "{nobody:?}"
    );
    assert_stops_cleanly(first);
}

#[test]
fn semshared_cleanup_leaves_a_live_daemon_alone_and_removes_everything_a_killed_one_left() {
    let prefix = ShmPrefix::new("cleanup");
    let mut daemon = Daemon::start(&prefix, &DaemonConfig::new("cleanup"));
    let cleanup = || {
        let output = std::process::Command::new(semshared_bin())
            .args(["cleanup", "--prefix", prefix.as_str()])
            .output()
            .expect("semshared runs");
        assert!(output.status.success(), "{output:?}");
        String::from_utf8_lossy(&output.stdout).into_owned()
    };

    let pid = daemon.process.pid();
    let files = prefix.files();
    let report = cleanup();
    assert!(
        report.contains(&format!(
            "alive, left alone: node \"semshared\" of process {pid}"
        )),
        "{report}"
    );
    assert_eq!(
        prefix.files().len(),
        files.len(),
        "a live daemon's files stay"
    );

    daemon.process.kill9();
    let report = cleanup();
    assert!(
        report.contains("removed the resources of 1 dead node(s)")
            && report.contains("no node is left on the prefix"),
        "{report}"
    );
    assert_eq!(prefix.files(), Vec::<std::path::PathBuf>::new());
}
