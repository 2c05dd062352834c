//! The waker: a socket pair whose reading end is attached to the IPC thread's wait set, so that
//! the join stage, which is no iceoryx2 node, can end that wait when it queued a finished pair.

use std::sync::Arc;

use iceoryx2_bb_posix::socket_pair::StreamingSocket;

/// The writing end, for the join stage: one byte per finished pair. Clones write to the same
/// socket (the join stages of the model serving and of one being swapped in).
#[derive(Clone, Debug)]
pub struct PairWaker(Arc<StreamingSocket>);

impl PairWaker {
    /// Wakes the IPC thread's wait set. A failure (the socket's buffer is full of bytes the IPC
    /// thread has not read yet, so it will wake anyway; or the IPC thread is gone) is logged.
    pub fn wake(&self) {
        if let Err(err) = self.0.try_send(&[1]) {
            tracing::warn!(?err, "cannot wake the IPC thread");
        }
    }
}

/// The reading end, attached to the IPC thread's wait set.
#[derive(Debug)]
pub struct PairWakeups(pub(super) StreamingSocket);

impl PairWakeups {
    /// Reads every byte written so far, without blocking.
    pub(super) fn drain(&self) {
        let mut bytes = [0u8; 64];
        loop {
            match self.0.try_receive(&mut bytes) {
                Ok(n) if n == bytes.len() => continue,
                Ok(_) => break,
                Err(err) => {
                    tracing::warn!(?err, "cannot read the pipeline's waker");
                    break;
                }
            }
        }
    }
}

/// The socket pair could not be made.
#[derive(Debug, thiserror::Error)]
#[error("cannot create the pipeline's waker socket pair: {0}")]
pub struct WakerError(String);

/// A connected waker: the join stage's end and the IPC thread's.
pub fn waker_pair() -> Result<(PairWaker, PairWakeups), WakerError> {
    let (tx, rx) = StreamingSocket::create_pair().map_err(|err| WakerError(format!("{err:?}")))?;
    Ok((PairWaker(Arc::new(tx)), PairWakeups(rx)))
}
