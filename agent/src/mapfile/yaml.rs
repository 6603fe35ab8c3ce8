//! The map_server YAML: parsing with validation, and writing as map_saver does.

use super::pixels::{Interpretation, MapMode};
use serde::Deserialize;

/// What a map YAML holds, validated.
#[derive(Clone, Debug, PartialEq)]
pub struct MapYaml {
    /// The image path as written (relative paths are relative to the YAML's folder).
    pub image: String,
    /// Metres per cell.
    pub resolution: f64,
    /// Pose of the lower-left pixel's corner: x, y (metres), yaw (radians).
    pub origin: [f64; 3],
    /// How to read the pixels.
    pub interpretation: Interpretation,
}

/// The raw YAML document; `negate` is an int in map_saver's output but a bool in some tools'.
#[derive(Deserialize)]
struct RawYaml {
    image: Option<String>,
    resolution: Option<f64>,
    origin: Option<Vec<f64>>,
    negate: Option<IntOrBool>,
    occupied_thresh: Option<f64>,
    free_thresh: Option<f64>,
    mode: Option<String>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum IntOrBool {
    Int(i64),
    Bool(bool),
}

/// A problem with the YAML's content.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum YamlError {
    /// Not YAML, or not a mapping of the expected types.
    #[error("not a map_server YAML: {0}")]
    Syntax(String),
    /// A required key is absent.
    #[error("missing key `{0}`")]
    Missing(&'static str),
    /// A key has a value that makes no sense.
    #[error("key `{key}`: {reason}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

fn invalid(key: &'static str, reason: impl Into<String>) -> YamlError {
    YamlError::Invalid {
        key,
        reason: reason.into(),
    }
}

impl MapYaml {
    /// Parses and validates the text of a map YAML.
    pub fn parse(text: &str) -> Result<Self, YamlError> {
        let raw: RawYaml =
            serde_norway::from_str(text).map_err(|e| YamlError::Syntax(e.to_string()))?;
        let image = raw.image.ok_or(YamlError::Missing("image"))?;
        if image.trim().is_empty() {
            return Err(invalid("image", "is empty"));
        }
        let resolution = raw.resolution.ok_or(YamlError::Missing("resolution"))?;
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(invalid(
                "resolution",
                format!("{resolution} is not positive"),
            ));
        }
        let origin = raw.origin.ok_or(YamlError::Missing("origin"))?;
        let origin: [f64; 3] = match origin.as_slice() {
            [x, y, yaw] => [*x, *y, *yaw],
            // Some tools write only x and y.
            [x, y] => [*x, *y, 0.0],
            other => {
                return Err(invalid(
                    "origin",
                    format!("needs [x, y, yaw], got {} numbers", other.len()),
                ));
            }
        };
        if origin.iter().any(|v| !v.is_finite()) {
            return Err(invalid("origin", "has a non-finite number"));
        }
        let negate = match raw.negate {
            None => false,
            Some(IntOrBool::Bool(b)) => b,
            Some(IntOrBool::Int(0)) => false,
            Some(IntOrBool::Int(1)) => true,
            Some(IntOrBool::Int(n)) => return Err(invalid("negate", format!("{n} is not 0 or 1"))),
        };
        let defaults = Interpretation::default();
        let occupied_thresh = raw.occupied_thresh.unwrap_or(defaults.occupied_thresh);
        let free_thresh = raw.free_thresh.unwrap_or(defaults.free_thresh);
        for (key, v) in [
            ("occupied_thresh", occupied_thresh),
            ("free_thresh", free_thresh),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(key, format!("{v} is outside 0..=1")));
            }
        }
        if free_thresh > occupied_thresh {
            return Err(invalid(
                "free_thresh",
                format!("{free_thresh} is above occupied_thresh {occupied_thresh}"),
            ));
        }
        let mode = match raw.mode.as_deref() {
            None => MapMode::Trinary,
            Some(m) => MapMode::parse(m.trim())
                .ok_or_else(|| invalid("mode", format!("`{m}` is not trinary, scale or raw")))?,
        };
        Ok(Self {
            image,
            resolution,
            origin,
            interpretation: Interpretation {
                mode,
                negate,
                occupied_thresh,
                free_thresh,
            },
        })
    }

    /// The YAML text, laid out as map_saver writes it (floats in shortest exact form).
    pub fn to_text(&self) -> String {
        let i = &self.interpretation;
        format!(
            "image: {}\nmode: {}\nresolution: {:?}\norigin: [{:?}, {:?}, {:?}]\nnegate: {}\noccupied_thresh: {:?}\nfree_thresh: {:?}\n",
            self.image,
            i.mode.as_str(),
            self.resolution,
            self.origin[0],
            self.origin[1],
            self.origin[2],
            u8::from(i.negate),
            i.occupied_thresh,
            i.free_thresh,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_map_saver_output() {
        let y = MapYaml::parse(
            "image: hbrs_c069.pgm\nresolution: 0.050000\norigin: [-8.000000, -8.000000, 0.000000]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
        )
        .unwrap();
        assert_eq!(y.image, "hbrs_c069.pgm");
        assert_eq!(y.resolution, 0.05);
        assert_eq!(y.origin, [-8.0, -8.0, 0.0]);
        assert_eq!(y.interpretation, Interpretation::default());
    }

    #[test]
    fn parses_yaw_negate_bool_and_mode() {
        let y = MapYaml::parse(
            "image: a.png\nresolution: 0.1\norigin: [1.5, -2, 0.7853981633974483]\nnegate: true\nmode: scale\noccupied_thresh: 0.8\nfree_thresh: 0.1",
        )
        .unwrap();
        assert_eq!(y.origin, [1.5, -2.0, std::f64::consts::FRAC_PI_4]);
        assert!(y.interpretation.negate);
        assert_eq!(y.interpretation.mode, MapMode::Scale);
    }

    #[test]
    fn rejects_bad_documents_with_the_key_named() {
        let cases = [
            ("resolution: 0.05\norigin: [0,0,0]", "missing key `image`"),
            ("image: a.pgm\norigin: [0,0,0]", "missing key `resolution`"),
            (
                "image: a.pgm\nresolution: -1\norigin: [0,0,0]",
                "key `resolution`",
            ),
            (
                "image: a.pgm\nresolution: 0.05\norigin: [0]",
                "key `origin`",
            ),
            (
                "image: a.pgm\nresolution: 0.05\norigin: [0,0,0]\nnegate: 7",
                "key `negate`",
            ),
            (
                "image: a.pgm\nresolution: 0.05\norigin: [0,0,0]\nmode: fancy",
                "key `mode`",
            ),
            (
                "image: a.pgm\nresolution: 0.05\norigin: [0,0,0]\nfree_thresh: 0.9\noccupied_thresh: 0.5",
                "key `free_thresh`",
            ),
            ("image: [unclosed", "not a map_server YAML"),
            ("just a string", "not a map_server YAML"),
        ];
        for (text, want) in cases {
            let err = MapYaml::parse(text).unwrap_err().to_string();
            assert!(err.contains(want), "{text:?}: got {err:?}, want {want:?}");
        }
    }

    #[test]
    fn text_round_trips() {
        let y = MapYaml {
            image: "merged.pgm".into(),
            resolution: 0.05,
            origin: [-26.392004, -10.123681, 0.1],
            interpretation: Interpretation::default(),
        };
        assert_eq!(MapYaml::parse(&y.to_text()).unwrap(), y);
    }
}
