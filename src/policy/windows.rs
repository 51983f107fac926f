//! Training windows over episodes, as DP3's sequence sampler cuts them: every start from
//! `−(n_obs_steps − 1)` to `L − horizon + n_action_steps − 1` of an episode of `L` frames, the
//! frames outside the episode filled by repeating its first or last frame. The policy sees the
//! first `n_obs_steps` frames of a window and learns all `horizon` actions; at run time it
//! executes actions `n_obs_steps − 1 …` for `n_action_steps` steps.

use crate::error::{Error, Result};

/// Horizon and step counts of a policy (DemoGen's DP3: 8 / 2 / 5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Steps {
    /// Frames of a window (actions predicted), divisible by 4 (the U-Net halves it twice).
    pub horizon: usize,
    /// Observations the policy is conditioned on.
    pub n_obs_steps: usize,
    /// Actions executed per prediction.
    pub n_action_steps: usize,
}

impl Default for Steps {
    /// DemoGen's: horizon 8, 2 observations, 5 actions.
    fn default() -> Steps {
        Steps { horizon: 8, n_obs_steps: 2, n_action_steps: 5 }
    }
}

impl Steps {
    /// Checks the counts: a positive horizon divisible by 4, at least one observation and one
    /// action, and the executed actions within the horizon (from `n_obs_steps − 1`).
    pub fn validate(&self) -> Result<()> {
        let bad = |problem: String| Error::InvalidValue { what: format!("policy steps {self:?}"), problem };
        if self.horizon == 0 || !self.horizon.is_multiple_of(4) {
            return Err(bad(format!("horizon {} must be a positive multiple of 4", self.horizon)));
        }
        if self.n_obs_steps == 0 || self.n_action_steps == 0 {
            return Err(bad("needs at least one observation and one action step".into()));
        }
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon {
            return Err(bad(format!(
                "actions {}..{} run past the horizon {}",
                self.n_obs_steps - 1,
                self.n_obs_steps - 1 + self.n_action_steps,
                self.horizon
            )));
        }
        Ok(())
    }
}

/// One window: for each of its `horizon` positions, the dataset frame it shows.
pub type Window = Vec<usize>;

/// Every window of the episodes ending (exclusive, cumulative) at `episode_ends`. Errors:
/// invalid steps, ends that do not increase.
pub fn windows(episode_ends: &[usize], steps: &Steps) -> Result<Vec<Window>> {
    steps.validate()?;
    let mut out = Vec::new();
    let mut start = 0;
    for (e, &end) in episode_ends.iter().enumerate() {
        if end <= start {
            return Err(Error::InvalidValue {
                what: format!("episode {e}"),
                problem: format!("ends at frame {end}, not after its start {start}"),
            });
        }
        let length = end - start;
        let first = -(steps.n_obs_steps as isize - 1);
        let last = length as isize - steps.horizon as isize + steps.n_action_steps as isize - 1;
        for w in first..=last {
            out.push(
                (0..steps.horizon as isize).map(|k| start + (w + k).clamp(0, length as isize - 1) as usize).collect(),
            );
        }
        start = end;
    }
    Ok(out)
}
