//! A 2D lidar: beams raycast on the world's grid, with range noise, dropouts and limits.
//!
//! Each beam walks the exact sequence of cells it crosses ([`crate::raycast`]) from the sensor
//! until the first wall cell; the true range is where it enters that cell, so in a world whose
//! walls lie on cell faces it is exact. A beam that reaches an outside cell, leaves the grid or
//! runs past the maximum range returns nothing, like a real lidar's "no echo"; so does a hit
//! closer than the minimum range and, with [`LidarSpec::dropout_prob`], any beam at random.
//! Range noise is Gaussian with a standard deviation of `max(range_sigma_frac · r,
//! range_sigma_min_m)`; a noisy range outside the limits is also reported as no hit.

use crate::noise::gaussian;
use crate::raycast::CellWalk;
use crate::world::{OUTSIDE, WALL, World};
use engine::geometry::Se2;
use nalgebra::{Point2, Vector2};
use rand::Rng;
use std::f64::consts::TAU;

/// What the sensor is like.
#[derive(Clone, Debug, PartialEq)]
pub struct LidarSpec {
    /// Number of beams per scan.
    pub beams: usize,
    /// Angle of the first beam in the sensor frame (counter-clockwise from x).
    pub first_angle_rad: f64,
    /// Angular span: beams are evenly spaced; a full turn does not repeat the first beam.
    pub fov_rad: f64,
    /// Closer hits are not reported.
    pub min_range_m: f64,
    /// Hits beyond this are not reported.
    pub max_range_m: f64,
    /// Range noise standard deviation as a share of the range.
    pub range_sigma_frac: f64,
    /// Smallest range noise standard deviation.
    pub range_sigma_min_m: f64,
    /// Chance that any beam returns nothing.
    pub dropout_prob: f64,
    /// Scans per second (used by whoever schedules scans).
    pub rate_hz: f64,
}

impl LidarSpec {
    /// A YDLidar X4-like sensor: 360 beams over a full turn, 0.12 to 10 m, range noise 1% of
    /// the range but at least 2 cm, 1% dropouts, 7 scans per second.
    pub fn ydlidar_x4() -> Self {
        Self {
            beams: 360,
            first_angle_rad: -std::f64::consts::PI,
            fov_rad: TAU,
            min_range_m: 0.12,
            max_range_m: 10.0,
            range_sigma_frac: 0.01,
            range_sigma_min_m: 0.02,
            dropout_prob: 0.01,
            rate_hz: 7.0,
        }
    }

    /// The same sensor without noise or dropouts: exact, deterministic ranges.
    pub fn noise_free(self) -> Self {
        Self {
            range_sigma_frac: 0.0,
            range_sigma_min_m: 0.0,
            dropout_prob: 0.0,
            ..self
        }
    }

    /// Range noise standard deviation at a true range.
    pub fn range_sigma_m(&self, range_m: f64) -> f64 {
        (self.range_sigma_frac * range_m).max(self.range_sigma_min_m)
    }

    /// Angle between neighbouring beams.
    pub fn angle_step_rad(&self) -> f64 {
        let full_turn = self.fov_rad >= TAU - 1e-9;
        match (self.beams, full_turn) {
            (0 | 1, _) => 0.0,
            (n, true) => self.fov_rad / n as f64,
            (n, false) => self.fov_rad / (n - 1) as f64,
        }
    }

    /// Angle of beam `i` in the sensor frame.
    pub fn beam_angle_rad(&self, i: usize) -> f64 {
        self.first_angle_rad + self.angle_step_rad() * i as f64
    }
}

/// One scan: a range (or no hit) per beam, with the beam angles in the sensor frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Scan {
    /// Measured range per beam; `None` for no echo (nothing in range, too close, dropout).
    pub ranges_m: Vec<Option<f32>>,
    /// Beam angles in the sensor frame, counter-clockwise from x.
    pub angles_rad: Vec<f32>,
}

impl Scan {
    /// The beams that hit, as `(angle_rad, range_m)`.
    pub fn hits(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.angles_rad
            .iter()
            .zip(&self.ranges_m)
            .filter_map(|(&a, r)| r.map(|r| (f64::from(a), f64::from(r))))
    }

    /// The hit points in the sensor frame.
    pub fn points_sensor_m(&self) -> Vec<Point2<f64>> {
        self.hits()
            .map(|(a, r)| Point2::new(r * a.cos(), r * a.sin()))
            .collect()
    }
}

/// Takes one scan of `world` from a sensor at `world_from_sensor`.
pub fn scan<R: Rng + ?Sized>(
    world: &World,
    world_from_sensor: &Se2,
    spec: &LidarSpec,
    rng: &mut R,
) -> Scan {
    let mut ranges_m = Vec::with_capacity(spec.beams);
    let mut angles_rad = Vec::with_capacity(spec.beams);
    for i in 0..spec.beams {
        let angle = spec.beam_angle_rad(i);
        angles_rad.push(angle as f32);
        let dropped = spec.dropout_prob > 0.0 && rng.random_bool(spec.dropout_prob.min(1.0));
        let truth = true_range_m(world, world_from_sensor, angle, spec.max_range_m);
        let measured = truth.and_then(|r| {
            let noisy = r + gaussian(rng, spec.range_sigma_m(r));
            (!dropped && r >= spec.min_range_m)
                .then_some(noisy)
                .filter(|m| (spec.min_range_m..=spec.max_range_m).contains(m))
        });
        ranges_m.push(measured.map(|r| r as f32));
    }
    Scan {
        ranges_m,
        angles_rad,
    }
}

/// Exact distance along a beam at `angle_rad` (sensor frame) to the first wall cell, or `None`
/// if the beam meets an outside cell, leaves the grid or goes farther than `max_range_m`.
/// A sensor inside a wall cell sees it at range 0.
pub fn true_range_m(
    world: &World,
    world_from_sensor: &Se2,
    angle_rad: f64,
    max_range_m: f64,
) -> Option<f64> {
    let geo = world.geometry();
    let res = geo.res_m_per_cell();
    let origin = geo.cell_coords(world_from_sensor.translation.vector.into());
    // Direction in the grid's cell frame: sensor yaw plus beam angle, less the grid's yaw.
    let yaw = world_from_sensor.rotation.angle() + angle_rad - geo.map_from_grid().rotation.angle();
    let dir = Vector2::new(yaw.cos(), yaw.sin());
    let (w, h) = (i64::from(geo.width()), i64::from(geo.height()));
    let grid = world.grid();
    for cell in CellWalk::new(origin, dir, max_range_m / res) {
        if cell.col < 0 || cell.row < 0 || cell.col >= w || cell.row >= h {
            return None;
        }
        match grid.get(cell.col as u32, cell.row as u32) {
            Some(WALL) => return Some(cell.t_enter * res).filter(|r| *r <= max_range_m),
            Some(OUTSIDE) | None => return None,
            Some(_) => {}
        }
    }
    None
}

#[cfg(test)]
mod tests;
