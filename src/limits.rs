//! What the machine can hold: sizes read from input files or flags are checked here before
//! anything is allocated for them, so an over-large count is a clear error naming the flag or
//! field instead of an aborted process ("memory allocation of … bytes failed").

use crate::error::{Error, Result};

/// The share of the memory available now that one request may take: the rest is left for the
/// process's other buffers and for the machine.
const SHARE_OF_AVAILABLE: f64 = 0.5;

/// Used where the available memory cannot be read (not Linux, or `/proc` hidden): 8 GiB.
const FALLBACK_BYTES: u64 = 8 << 30;

/// Bytes one request may allocate: half the memory available now (`MemAvailable` of
/// `/proc/meminfo`), or 8 GiB where that cannot be read.
pub fn allocation_limit() -> u64 {
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|text| {
        let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib.saturating_mul(1024))
    });
    available.map_or(FALLBACK_BYTES, |bytes| (bytes as f64 * SHARE_OF_AVAILABLE) as u64)
}

/// Checks that `count` items of `bytes_each` bytes fit [`allocation_limit`]. `what` names the
/// flag or field the count came from (`"--count"`, `"points.npy shape"`); the error says the
/// count, the bytes it needs and the limit.
pub fn check_allocation(what: &str, count: usize, bytes_each: usize) -> Result<()> {
    let limit = allocation_limit();
    let requested = (count as u64).saturating_mul(bytes_each as u64);
    if requested > limit {
        return Err(Error::LimitExceeded {
            what: format!("{what} = {count} × {bytes_each} bytes"),
            limit: "on bytes (half the memory available now)",
            requested,
            max: limit,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_beyond_memory_are_refused_with_their_name_and_small_ones_pass() {
        check_allocation("--count", 1000, 512).unwrap();
        let e = check_allocation("--count", usize::MAX / 2, 512).unwrap_err().to_string();
        assert!(e.contains("--count") && e.contains("half the memory available now"), "{e}");
        assert!(allocation_limit() > 1 << 20);
    }
}
