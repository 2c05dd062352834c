//! `system-sensor`: a sensor driver process for the system tests. Publishes deterministic frame
//! pairs (the bytes depend only on the sequence number) through `SensorClient` and reports every
//! step as one JSON line on stdout.
//!
//! ```text
//! system-sensor --prefix P --rig R --cam120 WxH --cam60 WxH [--period-ms N] [--hold-loan-at SEQ]
//!               [--first-sequence SEQ]
//! ```
//! `--first-sequence SEQ`: number the first pair SEQ (default 1), as a restarted driver would.
//! `--hold-loan-at SEQ`: after writing pair SEQ into its loaned sample, print `holding` and keep
//! the loan forever (so a test can kill the process while it holds a sample).
//!
//! Lines: `{"event":"ready"}`, `{"event":"published","sequence":S,"delivered_to":N}`,
//! `{"event":"holding","sequence":S}`, `{"event":"error","message":M}` (publishing goes on).

use std::io::Write;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use semshare_client::proto::{CameraId, RigName};
use semshare_client::{ImageWriteError, SensorClient, SensorGeometry};
use semshare_system_tests::{frame_byte, parse_size, print_json};

struct Args {
    prefix: String,
    rig: RigName,
    sizes: [(u32, u32); 2],
    period: Duration,
    hold_loan_at: Option<u64>,
    first_sequence: Option<u64>,
}

fn parse_args() -> Result<Args> {
    let mut args = std::env::args().skip(1);
    let (mut prefix, mut rig, mut cam120, mut cam60) = (None, None, None, None);
    let mut period = Duration::from_millis(20);
    let mut hold_loan_at = None;
    let mut first_sequence = None;
    while let Some(flag) = args.next() {
        let value = args
            .next()
            .with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--prefix" => prefix = Some(value),
            "--rig" => rig = Some(RigName::new(&value)?),
            "--cam120" => cam120 = Some(parse_size(&value)?),
            "--cam60" => cam60 = Some(parse_size(&value)?),
            "--period-ms" => period = Duration::from_millis(value.parse()?),
            "--hold-loan-at" => hold_loan_at = Some(value.parse()?),
            "--first-sequence" => first_sequence = Some(value.parse()?),
            other => bail!("unknown argument {other:?}"),
        }
    }
    Ok(Args {
        prefix: prefix.context("--prefix is required")?,
        rig: rig.context("--rig is required")?,
        sizes: [
            cam120.context("--cam120 is required")?,
            cam60.context("--cam60 is required")?,
        ],
        period,
        hold_loan_at,
        first_sequence,
    })
}

fn main() -> Result<()> {
    let args = parse_args()?;
    let mut sensor = SensorClient::new(
        &args.prefix,
        &args.rig,
        SensorGeometry::rgb(args.sizes[0], args.sizes[1]),
    )?;
    if let Some(sequence) = args.first_sequence {
        sensor.set_next_sequence(sequence);
    }
    print_json(&serde_json::json!({"event": "ready"}));
    loop {
        let result = sensor.publish_with(|pair| {
            let sequence = pair.sequence();
            for camera in CameraId::ALL {
                let image = pair.image(camera);
                let row_len = image.geometry().row_stride as usize;
                for y in 0..image.geometry().stored_rows() {
                    image.write_row_from_fn(|i| frame_byte(sequence, camera, y * row_len + i))?;
                }
            }
            if args.hold_loan_at == Some(sequence) {
                print_json(&serde_json::json!({"event": "holding", "sequence": sequence}));
                loop {
                    std::thread::sleep(Duration::from_secs(3600));
                }
            }
            Ok::<(), ImageWriteError>(())
        });
        match result {
            Ok(published) => print_json(&serde_json::json!({
                "event": "published",
                "sequence": published.sequence,
                "delivered_to": published.delivered_to,
            })),
            Err(error) => {
                print_json(&serde_json::json!({"event": "error", "message": error.to_string()}))
            }
        }
        std::io::stdout().flush()?;
        std::thread::sleep(args.period);
    }
}
