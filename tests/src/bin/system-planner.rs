//! `system-planner`: a planner process for the system tests. Receives matched label-map pairs
//! through `PlannerClient` and reports each as one JSON line on stdout, with a hash of each map.
//!
//! ```text
//! system-planner --prefix P --rig R [--hold-from SEQ]
//! ```
//! `--hold-from SEQ`: keep the first pair with a sequence of at least SEQ borrowed forever
//! (after printing it and `holding`), so a test can kill the process while it holds samples.
//! Lines: `{"event":"ready"}`,
//! `{"event":"pair","sequence":S,"cam120":H,"cam60":H,"headers":H,"mode":M,"model_id":I}` (H:
//! FNV-1a as a hex string: of each camera's labels; of both headers' wire bytes, CAM-120's
//! first), `{"event":"holding","sequence":S}`,
//! `{"event":"error","message":M}` (receiving goes on).

use std::time::Duration;

use anyhow::{Context, Result, bail};
use semshare_client::PlannerClient;
use semshare_client::proto::RigName;
use semshare_system_tests::{fnv1a, print_json};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let (mut prefix, mut rig, mut hold_from) = (None, None, None);
    while let Some(flag) = args.next() {
        let value = args
            .next()
            .with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--prefix" => prefix = Some(value),
            "--rig" => rig = Some(RigName::new(&value)?),
            "--hold-from" => hold_from = Some(value.parse::<u64>()?),
            other => bail!("unknown argument {other:?}"),
        }
    }
    let prefix = prefix.context("--prefix is required")?;
    let rig = rig.context("--rig is required")?;
    let mut planner = PlannerClient::new(&prefix, &rig)?;
    print_json(&serde_json::json!({"event": "ready"}));
    loop {
        match planner.wait_pair(Duration::from_millis(200)) {
            Ok(Some(pair)) => {
                print_json(&serde_json::json!({
                    "event": "pair",
                    "sequence": pair.sequence(),
                    "cam120": format!("{:016x}", fnv1a(pair.cam120.labels())),
                    "cam60": format!("{:016x}", fnv1a(pair.cam60.labels())),
                    "headers": format!("{:016x}", fnv1a(&[
                        pair.cam120.header().to_bytes(),
                        pair.cam60.header().to_bytes(),
                    ].concat())),
                    "mode": pair.cam120.header().mode,
                    "model_id": format!("{:016x}", pair.cam120.header().model_id),
                }));
                if hold_from.is_some_and(|first| pair.sequence() >= first) {
                    print_json(
                        &serde_json::json!({"event": "holding", "sequence": pair.sequence()}),
                    );
                    loop {
                        std::thread::sleep(Duration::from_secs(3600));
                    }
                }
            }
            Ok(None) => {}
            // SIGINT/SIGTERM: stop (the waits would return it again at once).
            Err(error) if error.termination_signal().is_some() => return Ok(()),
            Err(error) => {
                print_json(&serde_json::json!({"event": "error", "message": error.to_string()}));
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}
