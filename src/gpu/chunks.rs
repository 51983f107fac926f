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

/// Groups consecutive units `0..count` into chunks of at most `budget` bytes, greedily.
///
/// `cost(range)` is the bytes a chunk of those units needs; it must not decrease as the range
/// grows at its end (for example the larger of its output bytes and of the input span it reads).
/// Returns the unit ranges, covering `0..count` in order, none empty. A single unit over the
/// budget is an [`Error::LimitExceeded`] naming `what`.
pub fn split_by_budget(
    count: usize,
    budget: u64,
    what: &str,
    cost: impl Fn(Range<usize>) -> u64,
) -> Result<Vec<Range<usize>>> {
    let mut chunks = Vec::new();
    let mut start = 0;
    for index in 0..count {
        let alone = cost(index..index + 1);
        if alone > budget {
            return Err(Error::LimitExceeded {
                what: format!("{what} (unit {index})"),
                limit: "max_storage_buffer_binding_size",
                requested: alone,
                max: budget,
            });
        }
        if index > start && cost(start..index + 1) > budget {
            chunks.push(start..index);
            start = index;
        }
    }
    if start < count {
        chunks.push(start..count);
    }
    Ok(chunks)
}

/// [`split_by_budget`] for units whose costs simply add up.
pub fn split_additive(costs: &[u64], budget: u64, what: &str) -> Result<Vec<Range<usize>>> {
    let mut prefix = Vec::with_capacity(costs.len() + 1);
    prefix.push(0u64);
    for &c in costs {
        prefix.push(prefix[prefix.len() - 1] + c);
    }
    split_by_budget(costs.len(), budget, what, |r| prefix[r.end] - prefix[r.start])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_all_units_in_order_within_budget() {
        let costs = [4, 4, 4, 10, 1, 1, 9];
        let chunks = split_additive(&costs, 10, "test").unwrap();
        assert_eq!(chunks, vec![0..2, 2..3, 3..4, 4..6, 6..7]);
    }

    #[test]
    fn a_unit_over_budget_is_an_error() {
        let err = split_additive(&[4, 11], 10, "rows").unwrap_err();
        assert!(err.to_string().contains("rows (unit 1)"), "{err}");
    }

    #[test]
    fn no_units_no_chunks() {
        assert!(split_additive(&[], 10, "x").unwrap().is_empty());
    }
}
