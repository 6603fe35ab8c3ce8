//! RIHS01 type hashes (REP 2011), computed from the message definitions.
//!
//! rmw_zenoh puts a type's hash in every key, so a wrong hash (for the type or any type nested
//! in it) means keys that never match, silently. The hash is SHA-256 over the JSON of the
//! type's description as `rosidl_generator_type_description.calculate_type_hash` writes it:
//! `{"type_description": T, "referenced_type_descriptions": [R...]}` with every nested type
//! (transitively) in `R`, sorted by name; each description is `{"type_name": ..., "fields":
//! [{"name": ..., "type": {"type_id": ..., "capacity": ..., "string_capacity": ...,
//! "nested_type_name": ...}}]}`, fields in definition order, default values left out, and
//! Python's `json.dumps` separators `", "` and `": "`.

use sha2::{Digest, Sha256};
use std::collections::BTreeSet;

/// A field's type, as `type_description_interfaces/msg/FieldType` numbers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    /// A primitive or string: its `FIELD_TYPE_*` id.
    Plain(u8),
    /// An unbounded sequence of a primitive: its `FIELD_TYPE_*` id.
    PlainSequence(u8),
    /// Another message, `pkg/msg/Name`.
    Nested(&'static str),
    /// An unbounded sequence of another message.
    NestedSequence(&'static str),
}

/// `FIELD_TYPE_NESTED_TYPE`.
const NESTED: u8 = 1;
/// Added to an id for an unbounded sequence of it.
const UNBOUNDED_SEQUENCE: u8 = 144;

/// `FIELD_TYPE_INT8`.
pub const INT8: u8 = 2;
/// `FIELD_TYPE_INT32`.
pub const INT32: u8 = 6;
/// `FIELD_TYPE_UINT32`.
pub const UINT32: u8 = 7;
/// `FIELD_TYPE_FLOAT` (float32).
pub const FLOAT32: u8 = 10;
/// `FIELD_TYPE_DOUBLE` (float64).
pub const FLOAT64: u8 = 11;
/// `FIELD_TYPE_STRING`.
pub const STRING: u8 = 17;

impl FieldType {
    fn type_id(self) -> u8 {
        match self {
            Self::Plain(id) => id,
            Self::PlainSequence(id) => id + UNBOUNDED_SEQUENCE,
            Self::Nested(_) => NESTED,
            Self::NestedSequence(_) => NESTED + UNBOUNDED_SEQUENCE,
        }
    }

    fn nested(self) -> Option<&'static str> {
        match self {
            Self::Nested(name) | Self::NestedSequence(name) => Some(name),
            Self::Plain(_) | Self::PlainSequence(_) => None,
        }
    }
}

/// One field of a message definition.
pub type Field = (&'static str, FieldType);

use FieldType::{Nested, NestedSequence, Plain, PlainSequence};

/// The definitions this crate knows, as in their `.msg` files (Jazzy and Kilted; unchanged
/// since Humble).
pub fn definition(type_name: &str) -> Option<&'static [Field]> {
    Some(match type_name {
        "builtin_interfaces/msg/Time" => &[("sec", Plain(INT32)), ("nanosec", Plain(UINT32))],
        "std_msgs/msg/String" => &[("data", Plain(STRING))],
        "std_msgs/msg/Header" => &[
            ("stamp", Nested("builtin_interfaces/msg/Time")),
            ("frame_id", Plain(STRING)),
        ],
        "geometry_msgs/msg/Point" | "geometry_msgs/msg/Vector3" => &[
            ("x", Plain(FLOAT64)),
            ("y", Plain(FLOAT64)),
            ("z", Plain(FLOAT64)),
        ],
        "geometry_msgs/msg/Quaternion" => &[
            ("x", Plain(FLOAT64)),
            ("y", Plain(FLOAT64)),
            ("z", Plain(FLOAT64)),
            ("w", Plain(FLOAT64)),
        ],
        "geometry_msgs/msg/Pose" => &[
            ("position", Nested("geometry_msgs/msg/Point")),
            ("orientation", Nested("geometry_msgs/msg/Quaternion")),
        ],
        "geometry_msgs/msg/PoseStamped" => &[
            ("header", Nested("std_msgs/msg/Header")),
            ("pose", Nested("geometry_msgs/msg/Pose")),
        ],
        "geometry_msgs/msg/PoseArray" => &[
            ("header", Nested("std_msgs/msg/Header")),
            ("poses", NestedSequence("geometry_msgs/msg/Pose")),
        ],
        "geometry_msgs/msg/Transform" => &[
            ("translation", Nested("geometry_msgs/msg/Vector3")),
            ("rotation", Nested("geometry_msgs/msg/Quaternion")),
        ],
        "geometry_msgs/msg/TransformStamped" => &[
            ("header", Nested("std_msgs/msg/Header")),
            ("child_frame_id", Plain(STRING)),
            ("transform", Nested("geometry_msgs/msg/Transform")),
        ],
        "tf2_msgs/msg/TFMessage" => &[(
            "transforms",
            NestedSequence("geometry_msgs/msg/TransformStamped"),
        )],
        "nav_msgs/msg/MapMetaData" => &[
            ("map_load_time", Nested("builtin_interfaces/msg/Time")),
            ("resolution", Plain(FLOAT32)),
            ("width", Plain(UINT32)),
            ("height", Plain(UINT32)),
            ("origin", Nested("geometry_msgs/msg/Pose")),
        ],
        "nav_msgs/msg/OccupancyGrid" => &[
            ("header", Nested("std_msgs/msg/Header")),
            ("info", Nested("nav_msgs/msg/MapMetaData")),
            ("data", PlainSequence(INT8)),
        ],
        _ => return None,
    })
}

/// A type the hash needs but no definition is known for.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no definition of {0}")]
pub struct UnknownType(pub String);

/// The JSON the hash is taken over (exposed for tests and debugging).
pub fn hashable_json(
    type_name: &str,
    lookup: impl Fn(&str) -> Option<&'static [Field]>,
) -> Result<String, UnknownType> {
    let top = lookup(type_name).ok_or_else(|| UnknownType(type_name.to_owned()))?;
    // Every type reachable from the top one, sorted by name as the reference does.
    let mut referenced = BTreeSet::new();
    let mut pending: Vec<&'static str> = top.iter().filter_map(|(_, t)| t.nested()).collect();
    while let Some(name) = pending.pop() {
        if referenced.insert(name) {
            let fields = lookup(name).ok_or_else(|| UnknownType(name.to_owned()))?;
            pending.extend(fields.iter().filter_map(|(_, t)| t.nested()));
        }
    }
    let mut references = Vec::with_capacity(referenced.len());
    for name in &referenced {
        let fields = lookup(name).ok_or_else(|| UnknownType((*name).to_owned()))?;
        references.push(describe(name, fields));
    }
    Ok(format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
        describe(type_name, top),
        references.join(", ")
    ))
}

fn describe(type_name: &str, fields: &[Field]) -> String {
    let fields: Vec<String> = fields
        .iter()
        .map(|(name, ty)| {
            format!(
                "{{\"name\": {}, \"type\": {{\"type_id\": {}, \"capacity\": 0, \
                 \"string_capacity\": 0, \"nested_type_name\": {}}}}}",
                json_string(name),
                ty.type_id(),
                json_string(ty.nested().unwrap_or(""))
            )
        })
        .collect();
    format!(
        "{{\"type_name\": {}, \"fields\": [{}]}}",
        json_string(type_name),
        fields.join(", ")
    )
}

/// A JSON string as Python's `json.dumps(ensure_ascii=True)` writes it.
fn json_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            ' '..='~' => out.push(c),
            _ => {
                let mut units = [0u16; 2];
                for unit in c.encode_utf16(&mut units) {
                    out.push_str(&format!("\\u{unit:04x}"));
                }
            }
        }
    }
    out.push('"');
    out
}

/// The RIHS01 hash string of `type_name`, `RIHS01_` and 64 lowercase hex digits.
pub fn rihs01(type_name: &str) -> Result<String, UnknownType> {
    let json = hashable_json(type_name, definition)?;
    let digest = Sha256::digest(json.as_bytes());
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("RIHS01_{hex}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn string_matches_the_published_hash() {
        assert_eq!(
            rihs01("std_msgs/msg/String").unwrap(),
            "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
    }

    #[test]
    fn the_json_is_what_python_writes() {
        assert_eq!(
            hashable_json("std_msgs/msg/String", definition).unwrap(),
            "{\"type_description\": {\"type_name\": \"std_msgs/msg/String\", \"fields\": \
             [{\"name\": \"data\", \"type\": {\"type_id\": 17, \"capacity\": 0, \
             \"string_capacity\": 0, \"nested_type_name\": \"\"}}]}, \
             \"referenced_type_descriptions\": []}"
        );
        assert_eq!(json_string("a\"é"), "\"a\\\"\\u00e9\"");
    }

    #[test]
    fn nested_types_are_referenced_once_and_sorted() {
        let json = hashable_json("tf2_msgs/msg/TFMessage", definition).unwrap();
        let order = [
            "\"type_name\": \"builtin_interfaces/msg/Time\"",
            "\"type_name\": \"geometry_msgs/msg/Quaternion\"",
            "\"type_name\": \"geometry_msgs/msg/Transform\"",
            "\"type_name\": \"geometry_msgs/msg/TransformStamped\"",
            "\"type_name\": \"geometry_msgs/msg/Vector3\"",
            "\"type_name\": \"std_msgs/msg/Header\"",
        ];
        let at: Vec<usize> = order.iter().map(|s| json.find(s).unwrap()).collect();
        assert!(at.windows(2).all(|w| w[0] < w[1]), "{json}");
        assert_eq!(json.matches("\"type_name\": ").count(), 7);
    }

    #[test]
    fn a_missing_definition_is_an_error_not_a_wrong_hash() {
        let lookup = |name: &str| match name {
            "a/msg/A" => Some(&[("b", Nested("b/msg/B"))][..]),
            _ => None,
        };
        assert_eq!(
            hashable_json("a/msg/A", lookup),
            Err(UnknownType("b/msg/B".to_owned()))
        );
        assert!(rihs01("nope/msg/Nope").is_err());
    }
}
