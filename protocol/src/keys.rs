//! Identifiers and Zenoh key expressions.
//!
//! Every key lives under `swarm/<swarm>/<robot>/<kind>`. Ids are `[a-z0-9_-]{1,32}`, so they
//! never contain `/`, `*`, `$` or `?` and a key always splits into exactly four parts.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{IdError, KeyError};

/// Longest robot or swarm id, in bytes.
pub const MAX_ID_LEN: usize = 32;

/// First segment of every key.
pub const KEY_PREFIX: &str = "swarm";

fn validate_id(text: &str) -> Result<(), IdError> {
    if text.is_empty() {
        return Err(IdError::Empty);
    }
    if text.len() > MAX_ID_LEN {
        return Err(IdError::TooLong {
            len: text.len(),
            max: MAX_ID_LEN,
        });
    }
    if let Some((index, bad)) = text
        .char_indices()
        .find(|(_, c)| !matches!(c, 'a'..='z' | '0'..='9' | '_' | '-'))
    {
        return Err(IdError::BadChar { index, bad });
    }
    Ok(())
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
        pub struct $name(String);

        impl $name {
            /// Validates `text` as an id: `[a-z0-9_-]{1,32}`.
            pub fn new(text: &str) -> Result<Self, IdError> {
                validate_id(text)?;
                Ok(Self(text.to_owned()))
            }

            /// The id as text.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl fmt::Debug for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "{}({:?})", stringify!($name), self.0)
            }
        }

        impl FromStr for $name {
            type Err = IdError;
            fn from_str(text: &str) -> Result<Self, IdError> {
                Self::new(text)
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl Serialize for $name {
            fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
                serializer.serialize_str(&self.0)
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
                // The decoder reads the length prefix against its byte limit before allocating.
                let text = String::deserialize(deserializer)?;
                validate_id(&text).map_err(serde::de::Error::custom)?;
                Ok(Self(text))
            }
        }
    };
}

id_type!(
    /// A robot's name, unique within its swarm: `[a-z0-9_-]{1,32}`.
    RobotId
);
id_type!(
    /// A swarm's name, the namespace of its keys: `[a-z0-9_-]{1,32}`.
    SwarmId
);

/// What a key carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum KeyKind {
    /// `grid`: grid keyframes and deltas ([`crate::GridBody`]).
    Grid,
    /// `features`: ORB features of a grid revision ([`crate::FeaturesBody`]).
    Features,
    /// `pose`: the robot's pose in its own map frame ([`crate::PoseBody`]).
    Pose,
    /// `links`: the robot's pairwise alignments ([`crate::LinksBody`]).
    Links,
    /// `alive`: the liveliness token; carries no message.
    Alive,
    /// `snapshot`: the queryable answering with a full grid and features
    /// ([`crate::SnapshotBody`]).
    Snapshot,
    /// `goal`: the frontier the robot is heading for ([`crate::GoalBody`]).
    Goal,
}

impl KeyKind {
    /// Every kind, in key order.
    pub const ALL: [KeyKind; 7] = [
        KeyKind::Grid,
        KeyKind::Features,
        KeyKind::Pose,
        KeyKind::Links,
        KeyKind::Alive,
        KeyKind::Snapshot,
        KeyKind::Goal,
    ];

    /// The last key segment.
    pub fn as_str(self) -> &'static str {
        match self {
            KeyKind::Grid => "grid",
            KeyKind::Features => "features",
            KeyKind::Pose => "pose",
            KeyKind::Links => "links",
            KeyKind::Alive => "alive",
            KeyKind::Snapshot => "snapshot",
            KeyKind::Goal => "goal",
        }
    }

    fn parse(text: &str) -> Option<KeyKind> {
        KeyKind::ALL.into_iter().find(|kind| kind.as_str() == text)
    }
}

impl fmt::Display for KeyKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The key `swarm/<swarm>/<robot>/<kind>` on which `robot` publishes (or declares) `kind`.
pub fn key(swarm: &SwarmId, robot: &RobotId, kind: KeyKind) -> String {
    format!("{KEY_PREFIX}/{swarm}/{robot}/{kind}")
}

/// The wildcard `swarm/<swarm>/*/<kind>` matching `kind` for every robot of the swarm.
pub fn swarm_wildcard(swarm: &SwarmId, kind: KeyKind) -> String {
    format!("{KEY_PREFIX}/{swarm}/*/{kind}")
}

/// The wildcard `swarm/<swarm>/**` matching every key of the swarm.
pub fn swarm_everything(swarm: &SwarmId) -> String {
    format!("{KEY_PREFIX}/{swarm}/**")
}

/// A key parsed back into its parts.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ParsedKey {
    /// The swarm namespace.
    pub swarm: SwarmId,
    /// The robot that owns the key.
    pub robot: RobotId,
    /// What the key carries.
    pub kind: KeyKind,
}

/// Parses a concrete key (no wildcards) `swarm/<swarm>/<robot>/<kind>`.
pub fn parse_key(text: &str) -> Result<ParsedKey, KeyError> {
    let mut parts = text.split('/');
    let (Some(prefix), Some(swarm), Some(robot), Some(kind), None) = (
        parts.next(),
        parts.next(),
        parts.next(),
        parts.next(),
        parts.next(),
    ) else {
        return Err(KeyError::Shape);
    };
    if prefix != KEY_PREFIX {
        return Err(KeyError::Prefix);
    }
    let swarm = SwarmId::new(swarm).map_err(KeyError::Swarm)?;
    let robot = RobotId::new(robot).map_err(KeyError::Robot)?;
    let kind = KeyKind::parse(kind).ok_or(KeyError::Kind)?;
    Ok(ParsedKey { swarm, robot, kind })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip() {
        let swarm = SwarmId::new("lab-2").unwrap();
        let robot = RobotId::new("tb3_0").unwrap();
        for kind in KeyKind::ALL {
            let text = key(&swarm, &robot, kind);
            let parsed = parse_key(&text).unwrap();
            assert_eq!(parsed.swarm, swarm);
            assert_eq!(parsed.robot, robot);
            assert_eq!(parsed.kind, kind);
        }
        assert_eq!(key(&swarm, &robot, KeyKind::Grid), "swarm/lab-2/tb3_0/grid");
        assert_eq!(swarm_wildcard(&swarm, KeyKind::Pose), "swarm/lab-2/*/pose");
        assert_eq!(swarm_everything(&swarm), "swarm/lab-2/**");
    }

    #[test]
    fn ids_are_validated() {
        assert_eq!(RobotId::new(""), Err(IdError::Empty));
        assert!(matches!(
            RobotId::new(&"a".repeat(33)),
            Err(IdError::TooLong { len: 33, .. })
        ));
        assert!(RobotId::new(&"a".repeat(32)).is_ok());
        for bad in ["A", "a/b", "a*", "a b", "é", "a$", "a?"] {
            assert!(RobotId::new(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn bad_keys_are_typed_errors() {
        let check = |text: &str, expected: fn(&KeyError) -> bool| {
            let err = parse_key(text).unwrap_err();
            assert!(expected(&err), "{text}: {err:?}");
        };
        check("swarm/a/b", |e| matches!(e, KeyError::Shape));
        check("swarm/a/b/grid/x", |e| matches!(e, KeyError::Shape));
        check("swarms/a/b/grid", |e| matches!(e, KeyError::Prefix));
        check("swarm/*/b/grid", |e| matches!(e, KeyError::Swarm(_)));
        check("swarm/a/B/grid", |e| matches!(e, KeyError::Robot(_)));
        check("swarm/a/b/map", |e| matches!(e, KeyError::Kind));
        check("", |e| matches!(e, KeyError::Shape));
    }
}
