//! Reading CARMEN laser logs (`FLASER` lines), the real-data mode of the simulator.
//!
//! A `FLASER` line is: `FLASER n r_1 … r_n x y theta odom_x odom_y odom_theta ipc_stamp host
//! logger_stamp`, ranges in metres, poses in metres and radians. The beams span 180 degrees in
//! front of the robot, evenly from -90 to +90 degrees.

use engine::geometry::{Se2, se2};
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

/// More beams than any laser we know of has; a line claiming more is corrupt.
pub const MAX_BEAMS: usize = 4096;
/// Longest line accepted, in bytes.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// One laser scan with the pose it was taken from.
#[derive(Clone, Debug, PartialEq)]
pub struct LaserScan {
    /// Ranges in metres, from the rightmost beam to the leftmost.
    pub ranges_m: Vec<f32>,
    /// Laser pose in the log's world frame (SLAM-corrected in the bundled logs).
    pub world_from_laser: Se2,
    /// Odometry pose as logged.
    pub odom_from_robot: Se2,
    /// Logger timestamp, seconds.
    pub stamp_s: f64,
}

impl LaserScan {
    /// Angle of beam `i` in the laser frame: even spacing over 180 degrees, first beam at -90.
    pub fn beam_angle_rad(&self, i: usize) -> f64 {
        let n = self.ranges_m.len();
        if n < 2 {
            return 0.0;
        }
        -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * i as f64 / (n - 1) as f64
    }
}

/// A log line could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CarmenError {
    /// Reading failed.
    #[error("{path}: {source}")]
    Io {
        /// The log file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A FLASER line is malformed.
    #[error("{path}:{line}: {reason}")]
    Malformed {
        /// The log file.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
}

/// Reads every `FLASER` scan of a log, plain or gzip-compressed (by the `.gz` extension).
pub fn read_log(path: &Path) -> Result<Vec<LaserScan>, CarmenError> {
    let name = path.display().to_string();
    let io = |source| CarmenError::Io {
        path: name.clone(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let reader: Box<dyn Read> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(flate2::read::GzDecoder::new(file))
    } else {
        Box::new(file)
    };
    parse_log(BufReader::new(reader), &name)
}

/// Parses `FLASER` scans from any reader; `name` labels errors.
pub fn parse_log(mut reader: impl BufRead, name: &str) -> Result<Vec<LaserScan>, CarmenError> {
    let mut scans = Vec::new();
    let mut buf = Vec::new();
    let mut line_no = 0;
    loop {
        buf.clear();
        line_no += 1;
        // Bounded read: a line without an end is corrupt input, not a reason to fill memory.
        let n = (&mut reader)
            .take(MAX_LINE_BYTES as u64 + 1)
            .read_until(b'\n', &mut buf)
            .map_err(|source| CarmenError::Io {
                path: name.to_owned(),
                source,
            })?;
        if n == 0 {
            break;
        }
        let malformed = |reason: String| CarmenError::Malformed {
            path: name.to_owned(),
            line: line_no,
            reason,
        };
        if buf.len() > MAX_LINE_BYTES {
            return Err(malformed(format!(
                "line longer than {MAX_LINE_BYTES} bytes"
            )));
        }
        let line = std::str::from_utf8(&buf).map_err(|_| malformed("not UTF-8".into()))?;
        if line.starts_with("FLASER") {
            scans.push(parse_flaser(line).map_err(malformed)?);
        }
    }
    Ok(scans)
}

struct Fields<'a>(std::str::SplitAsciiWhitespace<'a>);

impl Fields<'_> {
    fn word(&mut self, what: &str) -> Result<&str, String> {
        self.0.next().ok_or_else(|| format!("missing {what}"))
    }

    fn num(&mut self, what: &str) -> Result<f64, String> {
        let f = self.word(what)?;
        let v: f64 = f
            .parse()
            .map_err(|_| format!("{what} `{f}` is not a number"))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{what} is not finite"))
        }
    }

    fn pose(&mut self) -> Result<Se2, String> {
        Ok(se2(self.num("x")?, self.num("y")?, self.num("theta")?))
    }
}

fn parse_flaser(line: &str) -> Result<LaserScan, String> {
    let mut f = Fields(line.split_ascii_whitespace());
    f.word("tag")?;
    let n = f.num("beam count")?;
    if n < 0.0 || n.fract() != 0.0 || n > MAX_BEAMS as f64 {
        return Err(format!(
            "beam count {n} is not a whole number up to {MAX_BEAMS}"
        ));
    }
    let n = n as usize;
    let mut ranges_m = Vec::with_capacity(n);
    for _ in 0..n {
        ranges_m.push(f.num("range")? as f32);
    }
    let world_from_laser = f.pose()?;
    let odom_from_robot = f.pose()?;
    f.num("ipc timestamp")?;
    f.word("host")?;
    let stamp_s = f.num("logger timestamp")?;
    Ok(LaserScan {
        ranges_m,
        world_from_laser,
        odom_from_robot,
        stamp_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/logs")
            .join(name)
    }

    #[test]
    fn reads_real_logs() {
        for (name, scans, beams) in [
            ("fhw-corrected.log.gz", 488, 180),
            ("belgioioso-corrected.log.gz", 395, 361),
        ] {
            let log = read_log(&fixture(name)).unwrap();
            assert_eq!(log.len(), scans, "{name}");
            assert!(log.iter().all(|s| s.ranges_m.len() == beams), "{name}");
            assert!(
                log.windows(2).all(|w| w[0].stamp_s <= w[1].stamp_s),
                "{name}"
            );
        }
    }

    #[test]
    fn parses_one_line_by_hand() {
        let text = "# comment\nODOM 0 0 0 0 0 0 0.1 host 0.1\nFLASER 3 1.0 2.5 3.0 1.5 -2 0.5 1.5 -2 0.5 10.0 pippo 10.5\n";
        let log = parse_log(text.as_bytes(), "t").unwrap();
        assert_eq!(log.len(), 1);
        let s = &log[0];
        assert_eq!(s.ranges_m, vec![1.0, 2.5, 3.0]);
        assert_eq!(
            engine::geometry::xytheta(&s.world_from_laser),
            (1.5, -2.0, 0.5)
        );
        assert_eq!(s.stamp_s, 10.5);
        assert!((s.beam_angle_rad(0) + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((s.beam_angle_rad(2) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn malformed_lines_name_the_line() {
        for (text, want) in [
            ("FLASER 3 1 2\n", "t:1: missing range"),
            (
                "\nFLASER 1 x 0 0 0 0 0 0 1 h 1\n",
                "t:2: range `x` is not a number",
            ),
            ("FLASER 4294967296 1\n", "t:1: beam count"),
            ("FLASER 1 1 0 0 0 0 0 0 1\n", "t:1: missing host"),
            (
                "FLASER 1 inf 0 0 0 0 0 0 1 h 1\n",
                "t:1: range is not finite",
            ),
        ] {
            let err = parse_log(text.as_bytes(), "t").unwrap_err().to_string();
            assert!(err.contains(want), "{text:?}: {err}");
        }
        let long = format!("FLASER {}\n", "1 ".repeat(MAX_LINE_BYTES));
        let err = parse_log(long.as_bytes(), "t").unwrap_err().to_string();
        assert!(err.contains("longer than"), "{err}");
    }
}
