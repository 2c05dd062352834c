//! The shared-memory borrow module: `Send` handles to bytes that one thread owns, lent to the
//! pipeline threads, and the only `unsafe` of the daemon's serving path.
//!
//! iceoryx2's samples of `ipc::Service` cannot leave the thread of their node, but the bytes
//! they point at are plain shared memory. The IPC thread gives a received frame sample to a
//! [`LentFrame`] and sends copies of its [`FrameBytes`] to the branch threads; it gives each
//! loaned label sample to a [`LentLabels`] and sends its one [`LabelBuffer`] to the thread that
//! writes the map. A lender hands its owner back ([`LentFrame::take_back`],
//! [`LentLabels::take_back`]) only once every handle is gone, and dropping a lender while a
//! handle lives leaks the owner instead of freeing bytes under a reader: no use of the safe API
//! can read freed bytes or write bytes another thread reads.
//!
//! Each lender counts its handles with a [`Lease`] (an `Arc<()>`), which the IPC thread reuses
//! from pair to pair, so lending allocates nothing.

use std::fmt::Debug;
use std::mem::ManuallyDrop;
use std::sync::Arc;

use iceoryx2::prelude::ZeroCopySend;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::Service;

/// Bytes that stay where they are, unchanged, while their owner lives and moves: a
/// shared-memory sample (a handle to a segment mapped for the life of its port) or a boxed
/// slice.
///
/// # Safety
/// [`StableBytes::stable_bytes`] returns the same address and length on every call for the life
/// of the value; moving the value does not move the bytes; nothing changes them but writes
/// through [`StableBytesMut::stable_bytes_mut`] of the same value.
pub unsafe trait StableBytes {
    /// The bytes.
    fn stable_bytes(&self) -> &[u8];
}

/// Writable bytes that stay where they are while their owner lives and moves: a loaned
/// shared-memory sample or a boxed slice.
///
/// # Safety
/// [`StableBytesMut::stable_bytes_mut`] returns the same address and length on every call for
/// the life of the value; moving the value does not move the bytes; nothing but the value reads
/// or writes them.
pub unsafe trait StableBytesMut {
    /// The bytes, writable.
    fn stable_bytes_mut(&mut self) -> &mut [u8];
}

// SAFETY: a received sample is a handle (an offset into the publisher's data segment, which the
// subscriber maps for its life); the publisher does not reuse a sample's chunk while a
// subscriber holds it, and a subscriber only reads it.
unsafe impl<S: Service, H: Debug + ZeroCopySend> StableBytes for Sample<S, [u8], H> {
    fn stable_bytes(&self) -> &[u8] {
        self.payload()
    }
}

// SAFETY: a loaned sample is a handle to a chunk of the publisher's own data segment that is
// this loan's alone (read and written only through it) until it is sent or dropped.
unsafe impl<S: Service, H: Debug + ZeroCopySend> StableBytesMut for SampleMut<S, [u8], H> {
    fn stable_bytes_mut(&mut self) -> &mut [u8] {
        self.payload_mut()
    }
}

// SAFETY: a boxed slice's heap block does not move with the box and cannot grow or shrink.
unsafe impl StableBytes for Box<[u8]> {
    fn stable_bytes(&self) -> &[u8] {
        self
    }
}

// SAFETY: as above.
unsafe impl StableBytesMut for Box<[u8]> {
    fn stable_bytes_mut(&mut self) -> &mut [u8] {
        self
    }
}

/// Counts the handles of one lender. A lease outside a lender has no handles: [`Lease::new`]
/// makes one, a lender's `take_back` returns it for the next loan.
#[derive(Debug, Default)]
pub struct Lease(Arc<()>);

impl Lease {
    /// A new lease (one small allocation).
    pub fn new() -> Lease {
        Lease::default()
    }

    /// No handle made under this lease is alive; `Acquire`: whatever a handle's thread did to
    /// the bytes happens before what follows.
    fn is_free(&mut self) -> bool {
        Arc::get_mut(&mut self.0).is_some()
    }
}

/// A read-only view of a lent frame's bytes; copies go to several threads.
#[derive(Clone, Debug)]
pub struct FrameBytes {
    ptr: *const u8,
    len: usize,
    _lease: Arc<()>,
}

// SAFETY: made only by `LentFrame::new`, whose owner's bytes stay valid and unchanged while any
// copy of the lease lives (the lender gives the owner back, or frees it, only when the lease is
// unique again); the bytes are only read, so reads from several threads are sound.
unsafe impl Send for FrameBytes {}

impl FrameBytes {
    /// The frame's bytes.
    pub fn bytes(&self) -> &[u8] {
        // SAFETY: this handle holds a copy of the lease, so the owner (and its stable bytes) is
        // alive and unchanged; the slice borrows the handle and cannot outlive it.
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }
}

/// An owner and the lease its handles count: what both lenders share. Gives the owner back
/// only when the lease is free, and leaks it when dropped under a handle.
#[derive(Debug)]
struct Lent<S> {
    owner: ManuallyDrop<S>,
    lease: Lease,
}

impl<S> Lent<S> {
    fn new(owner: S, lease: Lease) -> Lent<S> {
        Lent {
            owner: ManuallyDrop::new(owner),
            lease,
        }
    }

    fn take_back(mut self) -> Result<(S, Lease), Lent<S>> {
        if !self.lease.is_free() {
            return Err(self);
        }
        let mut this = ManuallyDrop::new(self);
        // SAFETY: `this` is never used or dropped again: each field is moved out exactly once.
        let (owner, lease) = unsafe {
            (
                ManuallyDrop::take(&mut this.owner),
                std::ptr::read(&this.lease),
            )
        };
        Ok((owner, lease))
    }
}

impl<S> Drop for Lent<S> {
    /// Frees the owner if no handle is out; leaks it otherwise (a handle's thread may still read
    /// or write its bytes).
    fn drop(&mut self) {
        if self.lease.is_free() {
            // SAFETY: dropped once, here; `owner` is not used after.
            unsafe { ManuallyDrop::drop(&mut self.owner) }
        }
    }
}

/// Owns a frame while [`FrameBytes`] handles to it are out.
#[derive(Debug)]
pub struct LentFrame<S: StableBytes>(Lent<S>);

impl<S: StableBytes> LentFrame<S> {
    /// Lends `owner`'s bytes: the lender and the first handle.
    pub fn new(owner: S, lease: Lease) -> (LentFrame<S>, FrameBytes) {
        let bytes = owner.stable_bytes();
        let handle = FrameBytes {
            ptr: bytes.as_ptr(),
            len: bytes.len(),
            _lease: Arc::clone(&lease.0),
        };
        (LentFrame(Lent::new(owner, lease)), handle)
    }

    /// The owner and the lease, once every handle is gone; else the lender unchanged.
    pub fn take_back(self) -> Result<(S, Lease), LentFrame<S>> {
        self.0.take_back().map_err(LentFrame)
    }
}

/// The one writable view of a lent label buffer.
#[derive(Debug)]
pub struct LabelBuffer {
    ptr: *mut u8,
    len: usize,
    _lease: Arc<()>,
}

// SAFETY: made only by `LentLabels::new`, which makes exactly one per owner and does not touch
// the owner's bytes until this (non-`Clone`) handle is dropped: one thread at a time accesses
// them, and the lease's reference count orders the accesses.
unsafe impl Send for LabelBuffer {}

impl LabelBuffer {
    /// The bytes, to be overwritten entirely.
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        // SAFETY: this handle is the only access to `ptr..ptr + len` while it lives (see the
        // `Send` impl); the slice borrows the handle mutably and cannot outlive it.
        unsafe { std::slice::from_raw_parts_mut(self.ptr, self.len) }
    }
}

/// Owns a label buffer while its [`LabelBuffer`] is out.
#[derive(Debug)]
pub struct LentLabels<S: StableBytesMut>(Lent<S>);

impl<S: StableBytesMut> LentLabels<S> {
    /// Lends `owner`'s bytes for writing: the lender and the buffer.
    pub fn new(mut owner: S, lease: Lease) -> (LentLabels<S>, LabelBuffer) {
        let bytes = owner.stable_bytes_mut();
        let handle = LabelBuffer {
            ptr: bytes.as_mut_ptr(),
            len: bytes.len(),
            _lease: Arc::clone(&lease.0),
        };
        (LentLabels(Lent::new(owner, lease)), handle)
    }

    /// The owner (with what the buffer wrote) and the lease, once the buffer is gone; else the
    /// lender unchanged.
    pub fn take_back(self) -> Result<(S, Lease), LentLabels<S>> {
        self.0.take_back().map_err(LentLabels)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;

    /// Boxed bytes that count their drops.
    struct Counted<'a>(Box<[u8]>, &'a AtomicUsize);

    impl Drop for Counted<'_> {
        fn drop(&mut self) {
            self.1.fetch_add(1, Ordering::SeqCst);
        }
    }

    // SAFETY: the box's bytes, as for `Box<[u8]>`.
    unsafe impl StableBytes for Counted<'_> {
        fn stable_bytes(&self) -> &[u8] {
            &self.0
        }
    }

    // SAFETY: as above; only the value touches the box.
    unsafe impl StableBytesMut for Counted<'_> {
        fn stable_bytes_mut(&mut self) -> &mut [u8] {
            &mut self.0
        }
    }

    #[test]
    fn a_frame_comes_back_only_when_every_handle_is_gone() {
        let (lent, handle) = LentFrame::new(vec![1u8, 2, 3].into_boxed_slice(), Lease::new());
        let copy = handle.clone();
        let reader =
            std::thread::spawn(move || copy.bytes().iter().map(|&b| u32::from(b)).sum::<u32>());
        assert_eq!(reader.join().unwrap(), 6u32);
        let lent = lent.take_back().expect_err("a handle is still out");
        assert_eq!(handle.bytes(), [1, 2, 3]);
        drop(handle);
        let (owner, mut lease) = lent.take_back().expect("every handle gone");
        assert_eq!(&*owner, [1, 2, 3]);
        assert!(lease.is_free());
        // The lease lends again.
        let (_lent, handle) = LentFrame::new(owner, lease);
        assert_eq!(handle.bytes(), [1, 2, 3]);
    }

    #[test]
    fn labels_written_on_another_thread_are_what_comes_back() {
        let (lent, mut buffer) = LentLabels::new(vec![0u8; 64].into_boxed_slice(), Lease::new());
        let lent = lent.take_back().expect_err("the buffer is out");
        std::thread::spawn(move || {
            for (k, b) in buffer.bytes_mut().iter_mut().enumerate() {
                *b = k as u8;
            }
        })
        .join()
        .unwrap();
        let (owner, _) = lent.take_back().expect("the buffer was dropped");
        assert!(owner.iter().enumerate().all(|(k, &b)| b == k as u8));
    }

    #[test]
    fn a_lender_dropped_under_a_handle_leaks_its_owner_and_frees_it_otherwise() {
        let drops = AtomicUsize::new(0);
        let (lent, handle) = LentFrame::new(Counted(vec![7u8; 4].into(), &drops), Lease::new());
        drop(lent);
        assert_eq!(drops.load(Ordering::SeqCst), 0, "freed under a reader");
        assert_eq!(handle.bytes(), [7; 4]);
        drop(handle);
        let (lent, buffer) = LentLabels::new(Counted(vec![0u8; 4].into(), &drops), Lease::new());
        drop(buffer);
        drop(lent);
        assert_eq!(drops.load(Ordering::SeqCst), 1);
        let (lent, _buffer) = LentLabels::new(Counted(vec![0u8; 4].into(), &drops), Lease::new());
        drop(lent);
        assert_eq!(drops.load(Ordering::SeqCst), 1, "freed under a writer");
    }
}
