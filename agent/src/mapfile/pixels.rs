//! How map_server turns grey levels into cell values, and back.

use engine::grid::{OCCUPIED, UNKNOWN};

/// map_server's `mode`: how a pixel's occupancy probability becomes a cell value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum MapMode {
    /// Above `occupied_thresh` occupied, below `free_thresh` free, else unknown.
    #[default]
    Trinary,
    /// Like trinary, but values between the thresholds scale linearly to 0..=100, and a
    /// transparent pixel is unknown.
    Scale,
    /// The grey level is the cell value (0..=100), anything else unknown.
    Raw,
}

impl MapMode {
    /// The YAML spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            MapMode::Trinary => "trinary",
            MapMode::Scale => "scale",
            MapMode::Raw => "raw",
        }
    }

    /// Parses the YAML spelling.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "trinary" => Some(MapMode::Trinary),
            "scale" => Some(MapMode::Scale),
            "raw" => Some(MapMode::Raw),
            _ => None,
        }
    }
}

/// Everything the YAML says about reading pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interpretation {
    /// How values are derived.
    pub mode: MapMode,
    /// Whiter means occupied when set.
    pub negate: bool,
    /// Probability above which a cell is occupied.
    pub occupied_thresh: f64,
    /// Probability below which a cell is free.
    pub free_thresh: f64,
}

impl Default for Interpretation {
    /// map_saver's defaults.
    fn default() -> Self {
        Self {
            mode: MapMode::Trinary,
            negate: false,
            occupied_thresh: 0.65,
            free_thresh: 0.196,
        }
    }
}

impl Interpretation {
    /// The cell value of one pixel (grey level averaged over colour channels, and its alpha),
    /// exactly as ROS 2's nav2 map_server computes it.
    pub fn cell(&self, grey: u8, alpha: u8) -> i8 {
        if self.mode == MapMode::Raw {
            return if grey <= OCCUPIED as u8 {
                grey as i8
            } else {
                UNKNOWN
            };
        }
        if self.mode == MapMode::Scale && alpha < u8::MAX {
            return UNKNOWN;
        }
        let shade = f64::from(grey) / 255.0;
        let occ = if self.negate { shade } else { 1.0 - shade };
        if occ > self.occupied_thresh {
            OCCUPIED
        } else if occ < self.free_thresh {
            0
        } else if self.mode == MapMode::Trinary {
            UNKNOWN
        } else {
            let ratio = (occ - self.free_thresh) / (self.occupied_thresh - self.free_thresh);
            (ratio * 100.0).round().clamp(0.0, 100.0) as i8
        }
    }

    /// A table giving, for each cell value 0..=100, the grey level that reads back as the closest
    /// value under this interpretation (scale mode; what map_saver does for trinary is in
    /// `Palette::MapSaverTrinary`).
    pub fn inverse_table(&self) -> [u8; 101] {
        let mut table = [0u8; 101];
        for (v, slot) in table.iter_mut().enumerate() {
            let v = v as i32;
            let best = (0..=u8::MAX)
                // Ties go to the level nearest the linear shade, which reads best by eye.
                .min_by_key(|&g| {
                    let got = i32::from(self.cell(g, u8::MAX));
                    let linear = if self.negate {
                        v * 255 / 100
                    } else {
                        255 - v * 255 / 100
                    };
                    ((got - v).abs(), (i32::from(g) - linear).abs())
                })
                .unwrap_or(0);
            *slot = best;
        }
        table
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_saver_levels_read_as_trinary() {
        let i = Interpretation::default();
        assert_eq!(i.cell(0, 255), 100);
        assert_eq!(i.cell(254, 255), 0);
        assert_eq!(i.cell(205, 255), -1);
        // Negated: white is occupied.
        let n = Interpretation { negate: true, ..i };
        assert_eq!(n.cell(255, 255), 100);
        assert_eq!(n.cell(0, 255), 0);
    }

    #[test]
    fn scale_mode_is_linear_between_thresholds_and_alpha_is_unknown() {
        let i = Interpretation {
            mode: MapMode::Scale,
            occupied_thresh: 0.75,
            free_thresh: 0.25,
            negate: false,
        };
        // grey 128: occ = 1 - 128/255 = 0.498; ratio = (0.498 - 0.25)/0.5 = 0.996 → 50.
        assert_eq!(i.cell(128, 255), 50);
        assert_eq!(i.cell(128, 0), -1);
        assert_eq!(i.cell(0, 255), 100);
        assert_eq!(i.cell(255, 255), 0);
    }

    #[test]
    fn raw_mode_passes_values() {
        let i = Interpretation {
            mode: MapMode::Raw,
            ..Interpretation::default()
        };
        assert_eq!(i.cell(37, 255), 37);
        assert_eq!(i.cell(100, 255), 100);
        assert_eq!(i.cell(101, 255), -1);
        assert_eq!(i.cell(255, 255), -1);
    }

    #[test]
    fn inverse_table_reads_back() {
        let i = Interpretation {
            mode: MapMode::Scale,
            ..Interpretation::default()
        };
        let t = i.inverse_table();
        assert_eq!(i.cell(t[0], 255), 0);
        assert_eq!(i.cell(t[100], 255), 100);
        // Every value map_server can produce from some grey level maps back to itself.
        for g in 0..=255u8 {
            let v = i.cell(g, 255);
            assert_eq!(i.cell(t[v as usize], 255), v, "grey {g}");
        }
    }
}
