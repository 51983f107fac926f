//! Counts of what crosses between host and device: the measure of a GPU path's design that holds
//! on any adapter.
//!
//! A GPU path that waits on the host every iteration, or moves its whole state each step, cannot
//! be fast on any GPU, however fast its kernels; and lavapipe's timings say nothing about a real
//! GPU. What the host waits for and what it moves are the same on every adapter, so the bench
//! records them per item (`host_waits_per_item`, `bytes_per_item`) and a design can be judged on
//! a machine without a GPU.
//!
//! The counter sits in [`super::GpuContext`] and counts every upload through
//! [`super::buffers`] (and the kernels' own initialised buffers), every read-back, and every
//! blocking wait ([`super::GpuContext::wait_idle`], which each read-back goes through). It is
//! shared by all threads using the context, so a measurement takes the difference of two
//! [`TransferCounter::snapshot`]s around work that runs alone. Burn's own transfers on a shared
//! device are not counted.

use std::sync::atomic::{AtomicU64, Ordering};

/// Running totals since the context was created (relaxed atomics: they are statistics).
#[derive(Debug, Default)]
pub struct TransferCounter {
    waits: AtomicU64,
    bytes_to_device: AtomicU64,
    bytes_from_device: AtomicU64,
}

/// A copy of the totals at one moment; subtract two to measure what happened between them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Transfers {
    /// Times the host blocked until the device finished its work.
    pub waits: u64,
    /// Bytes uploaded (buffers created from host data, uniforms).
    pub bytes_to_device: u64,
    /// Bytes read back to the host.
    pub bytes_from_device: u64,
}

impl Transfers {
    /// Bytes moved either way.
    pub fn bytes(&self) -> u64 {
        self.bytes_to_device + self.bytes_from_device
    }
}

impl std::ops::Sub for Transfers {
    type Output = Transfers;

    fn sub(self, earlier: Transfers) -> Transfers {
        Transfers {
            waits: self.waits.saturating_sub(earlier.waits),
            bytes_to_device: self.bytes_to_device.saturating_sub(earlier.bytes_to_device),
            bytes_from_device: self.bytes_from_device.saturating_sub(earlier.bytes_from_device),
        }
    }
}

impl TransferCounter {
    /// One blocking wait on the device.
    pub fn record_wait(&self) {
        self.waits.fetch_add(1, Ordering::Relaxed);
    }

    /// `bytes` uploaded.
    pub fn record_upload(&self, bytes: u64) {
        self.bytes_to_device.fetch_add(bytes, Ordering::Relaxed);
    }

    /// `bytes` read back.
    pub fn record_download(&self, bytes: u64) {
        self.bytes_from_device.fetch_add(bytes, Ordering::Relaxed);
    }

    /// The totals now.
    pub fn snapshot(&self) -> Transfers {
        Transfers {
            waits: self.waits.load(Ordering::Relaxed),
            bytes_to_device: self.bytes_to_device.load(Ordering::Relaxed),
            bytes_from_device: self.bytes_from_device.load(Ordering::Relaxed),
        }
    }
}
