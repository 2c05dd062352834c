//! `Send` handles to bytes inside samples that the IPC thread owns.
//!
//! iceoryx2's samples of `ipc::Service` cannot leave the thread of their node, but the bytes
//! they point at are plain shared memory. The IPC thread keeps each sample alive and untouched
//! while a branch thread reads (a frame) or writes (a label map) through one of these handles,
//! and takes the sample back only after the pipeline reported that frame pair done.

use std::mem::MaybeUninit;

/// A read-only view of a frame pair's payload, handed from the IPC thread to the branch threads.
#[derive(Clone, Copy, Debug)]
pub struct FrameBytes {
    ptr: *const u8,
    len: usize,
}

// SAFETY: a `FrameBytes` is only made by `FrameBytes::new` from a received frame sample, which the
// IPC thread keeps alive (in its in-flight table) and never mutates until every thread holding a
// copy of this handle has reported the frame pair done through the pipeline's channels; the
// bytes are only read, so shared reads from several threads are sound.
unsafe impl Send for FrameBytes {}

impl FrameBytes {
    /// A handle to `payload`.
    ///
    /// # Safety
    /// `payload` must stay valid, unmoved and unmodified until the last copy of the handle
    /// (and every slice made from it) is gone.
    pub unsafe fn new(payload: &[u8]) -> FrameBytes {
        FrameBytes {
            ptr: payload.as_ptr(),
            len: payload.len(),
        }
    }

    /// The payload's bytes.
    pub fn bytes(&self) -> &[u8] {
        // SAFETY: `new`'s contract keeps `ptr..ptr + len` valid and unmodified while the handle
        // lives; the slice borrows the handle, so it cannot outlive it.
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }
}

/// A writable view of a loaned label-map sample's payload, handed to exactly one branch thread.
#[derive(Debug)]
pub struct LabelBuffer {
    ptr: *mut u8,
    len: usize,
}

// SAFETY: a `LabelBuffer` is only made by `LabelBuffer::new` from a loaned label sample that the
// IPC thread keeps alive and does not touch until the branch owning this (non-`Clone`) handle
// has written it and reported the frame pair done; exactly one thread accesses the bytes at a
// time, and the channel hand-over orders the accesses.
unsafe impl Send for LabelBuffer {}

impl LabelBuffer {
    /// A handle to `payload`.
    ///
    /// # Safety
    /// `payload` must stay valid and unmoved, and nothing else may read or write it, until the
    /// handle is dropped.
    pub unsafe fn new(payload: &mut [MaybeUninit<u8>]) -> LabelBuffer {
        LabelBuffer {
            ptr: payload.as_mut_ptr().cast(),
            len: payload.len(),
        }
    }

    /// The bytes, to be overwritten entirely.
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        // SAFETY: `new`'s contract gives this handle exclusive access to `ptr..ptr + len`. The
        // bytes live in an `mmap`ed shared-memory segment: the kernel filled them (with zeros
        // or with earlier samples), so they are initialised memory to the compiler, and every
        // bit pattern is a valid `u8`.
        unsafe { std::slice::from_raw_parts_mut(self.ptr, self.len) }
    }
}
