//! The sender's current pairwise alignments, so peers can reuse and cross-check them.

use serde::{Deserialize, Serialize};

use crate::codec::{MAX_LINKS, MAX_RIVALS, bounded_vec};
use crate::error::InvalidBody;
use crate::keys::RobotId;
use crate::pose::{Pose2, at_most, finite};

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

/// The rivals of one link: the other placements of the peer's map that the sender's last
/// search of the pair found nearly as good (ranking at least a set share of the winner, slides
/// along a hallway included). A receiver re-verifies the link and checks these again on its own
/// copies of the maps, instead of searching the pair itself; they hold while neither map has
/// grown much past the known cells given here, and after that the pair is searched again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkRivals {
    /// Index in [`LinksBody::links`] of the link they belong to.
    pub link: u16,
    /// Known cells of the sender's map at that search.
    pub sender_known_cells: u64,
    /// Known cells of the peer's map at that search.
    pub peer_known_cells: u64,
    /// Each rival as a `sender_map_from_peer_map`, strongest first; at most [`MAX_RIVALS`].
    /// Empty: the search found none.
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_RIVALS>")]
    pub sender_map_from_peer_map: Vec<Pose2>,
}

/// All of the sender's current links.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LinksBody {
    /// At most [`MAX_LINKS`] links.
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_LINKS>")]
    pub links: Vec<Link>,
    /// Rivals of some of the links, at most one entry per link (minor 2; a sender of an older
    /// minor sends none). A link without an entry has rivals the sender does not know.
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_LINKS>")]
    pub rivals: Vec<LinkRivals>,
}

/// A links body as minor versions before 2 send it: links only.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub(crate) struct LinksBodyV1 {
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_LINKS>")]
    pub(crate) links: Vec<Link>,
}

impl From<LinksBodyV1> for LinksBody {
    fn from(v1: LinksBodyV1) -> Self {
        Self {
            links: v1.links,
            rivals: Vec::new(),
        }
    }
}

impl LinksBody {
    /// Links without rivals.
    pub fn of(links: Vec<Link>) -> Self {
        Self {
            links,
            rivals: Vec::new(),
        }
    }

    /// The rivals given for link `k`, if any.
    pub fn rivals_of(&self, k: usize) -> Option<&LinkRivals> {
        self.rivals.iter().find(|r| usize::from(r.link) == k)
    }

    /// Checks the protocol's rules: counts within [`MAX_LINKS`] and [`MAX_RIVALS`], finite
    /// transforms, confidence and acceptance in `[0, 1]`, rivals of existing links, one entry
    /// per link at most.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        at_most("links", self.links.len(), MAX_LINKS)?;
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
        at_most("link rivals", self.rivals.len(), self.links.len())?;
        for (k, entry) in self.rivals.iter().enumerate() {
            if usize::from(entry.link) >= self.links.len() {
                return Err(InvalidBody::OutOfRange {
                    field: "rivals.link",
                    value: f64::from(entry.link),
                });
            }
            if self.rivals[..k].iter().any(|e| e.link == entry.link) {
                return Err(InvalidBody::DuplicateRivals { link: entry.link });
            }
            at_most(
                "rivals of a link",
                entry.sender_map_from_peer_map.len(),
                MAX_RIVALS,
            )?;
            for pose in &entry.sender_map_from_peer_map {
                pose.validate("rivals.sender_map_from_peer_map")?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn link() -> Link {
        Link {
            peer: RobotId::new("r1").unwrap(),
            sender_map_epoch: 1,
            peer_map_epoch: 2,
            sender_map_from_peer_map: Pose2::new(1.0, 2.0, 0.5),
            confidence: 0.9,
            acceptance: 0.95,
            inliers: 100,
            sender_grid_revision: 3,
            peer_grid_revision: 4,
        }
    }

    fn rivals(link: u16, poses: Vec<Pose2>) -> LinkRivals {
        LinkRivals {
            link,
            sender_known_cells: 10,
            peer_known_cells: 20,
            sender_map_from_peer_map: poses,
        }
    }

    #[test]
    fn rivals_must_belong_to_one_link_each_and_be_finite() {
        let body = |r: Vec<LinkRivals>| LinksBody {
            links: vec![link(), link()],
            rivals: r,
        };
        let ok = body(vec![
            rivals(1, vec![Pose2::new(0.5, 0.0, 0.0)]),
            rivals(0, vec![]),
        ]);
        ok.validate().unwrap();
        assert_eq!(ok.rivals_of(1).map(|r| r.link), Some(1));
        assert!(ok.rivals_of(0).unwrap().sender_map_from_peer_map.is_empty());
        assert!(LinksBody::of(vec![link()]).rivals_of(0).is_none());
        assert!(matches!(
            body(vec![rivals(2, vec![])]).validate(),
            Err(InvalidBody::OutOfRange {
                field: "rivals.link",
                ..
            })
        ));
        assert_eq!(
            body(vec![rivals(1, vec![]), rivals(1, vec![])]).validate(),
            Err(InvalidBody::DuplicateRivals { link: 1 })
        );
        assert!(matches!(
            body(vec![rivals(0, vec![Pose2::new(f64::NAN, 0.0, 0.0)])]).validate(),
            Err(InvalidBody::NonFinite { .. })
        ));
        assert!(matches!(
            body(vec![rivals(0, vec![Pose2::default(); MAX_RIVALS + 1])]).validate(),
            Err(InvalidBody::TooMany { .. })
        ));
        // More entries than links.
        let three = LinksBody {
            links: vec![link()],
            rivals: vec![rivals(0, vec![]), rivals(0, vec![]), rivals(0, vec![])],
        };
        assert!(matches!(three.validate(), Err(InvalidBody::TooMany { .. })));
    }
}
