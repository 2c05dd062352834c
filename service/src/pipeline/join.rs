//! The join stage: where the two branches of a pair meet. The semantics sharing module will run
//! here; in baseline mode it only pairs the branches' reports and hands the pair back to the IPC
//! thread.

use crossbeam_channel::{Receiver, Sender};
use iceoryx2_bb_posix::socket_pair::StreamingSocket;

use super::{BranchReport, PAIRS_IN_FLIGHT, PairDone};

/// Pairs reports by slot; for each complete pair sends a [`PairDone`] and writes one byte to
/// `waker`, which wakes the IPC thread's wait set. Ends when both branches are gone.
pub fn run_join(reports: Receiver<BranchReport>, done: Sender<PairDone>, waker: StreamingSocket) {
    let mut pending: [[Option<BranchReport>; 2]; PAIRS_IN_FLIGHT] = Default::default();
    for report in reports {
        let slot = report.slot;
        let camera = report.camera.index();
        pending[slot][camera] = Some(report);
        if pending[slot].iter().all(Option::is_some) {
            let [cam120, cam60] = std::mem::take(&mut pending[slot]);
            let pair = PairDone {
                slot,
                reports: [
                    cam120.expect("checked above"),
                    cam60.expect("checked above"),
                ],
            };
            if done.send(pair).is_err() {
                return;
            }
            if let Err(err) = waker.try_send(&[1]) {
                tracing::warn!(?err, "cannot wake the IPC thread");
            }
        }
    }
}
