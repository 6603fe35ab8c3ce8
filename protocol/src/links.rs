//! The sender's current pairwise alignments, so peers can reuse and cross-check them.

use serde::{Deserialize, Serialize};

use crate::codec::{MAX_LINKS, bounded_vec};
use crate::error::InvalidBody;
use crate::keys::RobotId;
use crate::pose::{Pose2, finite};

/// One pairwise alignment result of the sender about one peer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Link {
    /// The peer whose map was aligned to the sender's.
    pub peer: RobotId,
    /// The sender's map epoch the alignment holds for.
    pub sender_map_epoch: u64,
    /// The peer's map epoch the alignment holds for.
    pub peer_map_epoch: u64,
    /// Takes points in the peer's map frame into the sender's map frame.
    pub sender_map_from_peer_map: Pose2,
    /// How sure the aligner is, in `[0, 1]`.
    pub confidence: f32,
    /// Acceptance index of the verification, `agree / (agree + disagree)`, in `[0, 1]`.
    pub acceptance: f32,
    /// Matches (or cells) consistent with the transform.
    pub inliers: u32,
    /// The sender's grid revision the alignment used.
    pub sender_grid_revision: u64,
    /// The peer's grid revision the alignment used.
    pub peer_grid_revision: u64,
}

/// All of the sender's current links.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LinksBody {
    /// At most [`MAX_LINKS`] links.
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_LINKS>")]
    pub links: Vec<Link>,
}

impl LinksBody {
    /// Checks the protocol's rules: count within [`MAX_LINKS`], finite transform, confidence
    /// and acceptance in `[0, 1]`.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        if self.links.len() > MAX_LINKS {
            return Err(InvalidBody::TooMany {
                what: "links",
                len: self.links.len() as u64,
                max: MAX_LINKS as u64,
            });
        }
        for link in &self.links {
            link.sender_map_from_peer_map
                .validate("link.sender_map_from_peer_map")?;
            for (field, value) in [
                ("link.confidence", link.confidence),
                ("link.acceptance", link.acceptance),
            ] {
                finite(field, f64::from(value))?;
                if !(0.0..=1.0).contains(&value) {
                    return Err(InvalidBody::OutOfRange {
                        field,
                        value: f64::from(value),
                    });
                }
            }
        }
        Ok(())
    }
}
