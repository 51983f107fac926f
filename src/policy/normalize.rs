//! DP3's "limits" normaliser: every channel mapped linearly from the training set's
//! [min, max] to [−1, 1]; a channel whose range is below `1e-4` (constant) is centred on 0
//! instead of stretched. Points are normalised per coordinate over every point of every frame.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Channels whose range is below this are centred, not scaled (DP3's `range_eps`).
pub const RANGE_EPS: f32 = 1e-4;

/// A per-channel affine map `y = scale · x + offset` to [−1, 1].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Per channel scale.
    pub scale: Vec<f32>,
    /// Per channel offset.
    pub offset: Vec<f32>,
}

impl Normalizer {
    /// Fitted on `rows` of `channels` values each (row-major, `rows.len()` a multiple of
    /// `channels`). Errors: no rows, a length that is not a multiple, a non-finite value (named
    /// by `what`, its row and channel).
    pub fn fit(what: &str, values: &[f32], channels: usize) -> Result<Normalizer> {
        if channels == 0 || values.is_empty() || !values.len().is_multiple_of(channels) {
            return Err(Error::InvalidValue {
                what: format!("{what} to normalise"),
                problem: format!("{} values are not rows of {channels} channels", values.len()),
            });
        }
        let (mut lo, mut hi) = (vec![f32::INFINITY; channels], vec![f32::NEG_INFINITY; channels]);
        for (i, v) in values.iter().enumerate() {
            if !v.is_finite() {
                return Err(Error::InvalidValue {
                    what: format!("{what} row {} channel {}", i / channels, i % channels),
                    problem: format!("{v} is not finite"),
                });
            }
            let c = i % channels;
            lo[c] = lo[c].min(*v);
            hi[c] = hi[c].max(*v);
        }
        let (scale, offset) = lo
            .iter()
            .zip(&hi)
            .map(|(&lo, &hi)| {
                if hi - lo < RANGE_EPS {
                    // Constant: shift to 0, keep the unit scale.
                    (1.0, -lo)
                } else {
                    let s = 2.0 / (hi - lo);
                    (s, -1.0 - s * lo)
                }
            })
            .unzip();
        Ok(Normalizer { scale, offset })
    }

    /// Channels.
    pub fn channels(&self) -> usize {
        self.scale.len()
    }

    /// Normalises `values` (rows of [`Normalizer::channels`]) in place.
    pub fn apply(&self, values: &mut [f32]) {
        let c = self.channels();
        for (i, v) in values.iter_mut().enumerate() {
            *v = self.scale[i % c] * *v + self.offset[i % c];
        }
    }

    /// Undoes [`Normalizer::apply`] in place.
    pub fn invert(&self, values: &mut [f32]) {
        let c = self.channels();
        for (i, v) in values.iter_mut().enumerate() {
            *v = (*v - self.offset[i % c]) / self.scale[i % c];
        }
    }
}
