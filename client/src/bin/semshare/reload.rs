//! `semshare reload`: ask the daemon to reload its weights and report what its heartbeats say.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use semshare_client::{StatusClient, StatusReceiveError, request_reload};

use crate::{Common, Ended};

/// Sends the request and waits up to `timeout` for a heartbeat that counts its outcome: a
/// reload (the model id it serves now) or a refusal (an error: the daemon's log says why).
pub fn run(common: &Common, timeout: Duration) -> Result<Ended> {
    let status = StatusClient::new(&common.prefix, &common.rig)
        .context("cannot open the status services")?;
    let before = match status.wait_heartbeat(Duration::from_secs(3)) {
        Ok(Some(heartbeat)) => heartbeat,
        Ok(None) => bail!(
            "no daemon serves rig {:?} on prefix {:?}: no heartbeat within 3 s",
            common.rig.as_str(),
            common.prefix
        ),
        Err(StatusReceiveError::Interrupted(signal)) => return Ok(Ended::Interrupted(signal)),
        Err(error) => return Err(error).context("cannot read the heartbeat"),
    };
    request_reload(&common.prefix, &common.rig).context("cannot send the reload request")?;
    eprintln!(
        "reload requested (serving model {:#018x}); waiting for the daemon",
        before.model_id
    );
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            bail!(
                "no reload outcome within {:.0} s (a large model warms up for a while; see \
                 the daemon's log)",
                timeout.as_secs_f64()
            );
        }
        let heartbeat = match status.wait_heartbeat(left) {
            Ok(Some(heartbeat)) => heartbeat,
            Ok(None) => continue,
            Err(StatusReceiveError::Interrupted(signal)) => return Ok(Ended::Interrupted(signal)),
            Err(error) => return Err(error).context("cannot read the heartbeat"),
        };
        if heartbeat.daemon_start_timestamp_ns != before.daemon_start_timestamp_ns {
            bail!("the daemon restarted before the reload's outcome was seen");
        }
        if heartbeat.reload_failures > before.reload_failures {
            bail!(
                "the daemon refused the weights (its log says why); model {:#018x} keeps serving",
                heartbeat.model_id
            );
        }
        if heartbeat.reloads > before.reloads {
            if heartbeat.model_id == before.model_id {
                println!(
                    "the weights are the model serving ({:#018x}): nothing to swap",
                    heartbeat.model_id
                );
            } else {
                println!(
                    "reloaded: model {:#018x} serves (was {:#018x})",
                    heartbeat.model_id, before.model_id
                );
            }
            return Ok(Ended::Complete);
        }
    }
}
