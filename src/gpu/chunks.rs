//! Splitting work that exceeds one storage binding into chunks that fit.
//!
//! A kernel describes its work as a sequence of *units* (a row block of a distance matrix, one
//! pair of point sets) each with a cost in bytes, in the order their outputs are laid out. The
//! planner groups consecutive units into chunks whose total cost stays within the budget (the
//! device's `max_storage_buffer_binding_size`: 128 MiB on lavapipe, up to 1 GiB here on real GPUs),
//! so that each chunk's buffers can be bound whole and chunks run one after another. Keeping the
//! order means each chunk's output is one contiguous range of the final result.

use std::ops::Range;

use crate::error::{Error, Result};

/// Groups consecutive units with the given byte `costs` into chunks of at most `budget` bytes.
///
/// Returns the unit ranges, covering `0..costs.len()` in order; none is empty unless `costs` is.
/// A single unit larger than the budget is an [`Error::LimitExceeded`] naming `what`.
pub fn split_by_budget(costs: &[u64], budget: u64, what: &str) -> Result<Vec<Range<usize>>> {
    let mut chunks = Vec::new();
    let mut start = 0;
    let mut used = 0u64;
    for (index, &cost) in costs.iter().enumerate() {
        if cost > budget {
            return Err(Error::LimitExceeded {
                what: format!("{what} (unit {index})"),
                limit: "max_storage_buffer_binding_size",
                requested: cost,
                max: budget,
            });
        }
        if used + cost > budget {
            chunks.push(start..index);
            start = index;
            used = 0;
        }
        used += cost;
    }
    if start < costs.len() {
        chunks.push(start..costs.len());
    }
    Ok(chunks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_all_units_in_order_within_budget() {
        let costs = [4, 4, 4, 10, 1, 1, 9];
        let chunks = split_by_budget(&costs, 10, "test").unwrap();
        assert_eq!(chunks, vec![0..2, 2..3, 3..4, 4..6, 6..7]);
    }

    #[test]
    fn a_unit_over_budget_is_an_error() {
        let err = split_by_budget(&[4, 11], 10, "rows").unwrap_err();
        assert!(err.to_string().contains("rows (unit 1)"), "{err}");
    }

    #[test]
    fn no_units_no_chunks() {
        assert!(split_by_budget(&[], 10, "x").unwrap().is_empty());
    }
}
