//! The sender's exploration goal: the frontier it is heading for, so that teammates pick others.
//!
//! A goal is a *claim*, not a lock: receivers carry it into their own frame through their
//! alignment of the sender's map and merely prefer other frontiers. It is republished at the
//! pose rate, so a claim a receiver has not heard for a while can be treated as withdrawn.

use serde::{Deserialize, Serialize};

use crate::error::InvalidBody;
use crate::pose::finite;

/// Where the sender is heading.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct GoalBody {
    /// The goal point `[x, y]` in metres in the sender's map frame; `None` withdraws the claim
    /// (nothing left to explore, or the sender is idle).
    pub target: Option<[f64; 2]>,
}

impl GoalBody {
    /// Checks the protocol's rules: a finite target.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        if let Some([x, y]) = self.target {
            finite("goal.target", x)?;
            finite("goal.target", y)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_finite_target_is_refused_and_none_is_fine() {
        assert!(GoalBody { target: None }.validate().is_ok());
        assert!(
            GoalBody {
                target: Some([1.0, -2.0])
            }
            .validate()
            .is_ok()
        );
        for bad in [[f64::NAN, 0.0], [0.0, f64::INFINITY]] {
            assert_eq!(
                GoalBody { target: Some(bad) }.validate(),
                Err(InvalidBody::NonFinite {
                    field: "goal.target"
                })
            );
        }
    }
}
