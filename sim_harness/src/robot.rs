//! A differential-drive robot: kinematics with collision against the world, and odometry that
//! drifts from the truth.
//!
//! [`DiffDrive::step`] integrates a velocity command exactly along its arc, after limiting it
//! to what the wheels can do, and checks the robot's disc against the world's grid at sub-steps
//! at most a quarter cell apart, with a margin of half a sub-step: every pose between two
//! checked ones is within that margin of one of them, so the disc never overlaps a wall (or
//! outside) cell, not even between checks. A sub-step that would collide ends the move there.
//!
//! [`Odometry`] accumulates the true motion increments with noise, per increment of signed
//! length `ds` and rotation `dθ`:
//! - `ds' = ds · (1 + trans_scale_bias) + N(0, trans_sigma² · |ds|)`,
//! - `dθ' = dθ + yaw_bias · |ds| + N(0, rot_sigma² · |dθ| + rot_per_m_sigma² · |ds|)`,
//!
//! so variances grow linearly with distance and angle travelled (a random walk, the same
//! whatever the step size) and the biases give systematic drift. The odometry frame is the
//! robot's start pose.

use crate::noise::gaussian;
use crate::world::World;
use engine::geometry::{Se2, se2};
use nalgebra::Vector2;
use rand::Rng;

/// A round differential-drive robot.
#[derive(Clone, Debug, PartialEq)]
pub struct DiffDrive {
    /// Distance between the wheels.
    pub wheel_base_m: f64,
    /// Top speed of each wheel (so also of the robot).
    pub max_speed_mps: f64,
    /// Top turn rate.
    pub max_turn_rps: f64,
    /// Radius of the robot's footprint.
    pub radius_m: f64,
}

impl Default for DiffDrive {
    /// A small indoor robot: 0.25 m wheel base, 0.5 m/s, 1.5 rad/s, 0.15 m radius.
    fn default() -> Self {
        Self {
            wheel_base_m: 0.25,
            max_speed_mps: 0.5,
            max_turn_rps: 1.5,
            radius_m: 0.15,
        }
    }
}

/// Where a step ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Motion {
    /// The robot's new pose.
    pub world_from_robot: Se2,
    /// The command was cut short by a wall: the robot stopped at the last clear sub-step.
    pub blocked: bool,
    /// The command actually executed, after the wheel limits.
    pub v_mps: f64,
    /// Turn rate actually executed.
    pub w_rps: f64,
}

impl DiffDrive {
    /// The command the wheels can execute: the turn rate clamped, then both scaled down
    /// together (keeping the curvature) until neither wheel exceeds its top speed.
    pub fn limit(&self, v_mps: f64, w_rps: f64) -> (f64, f64) {
        let finite = |x: f64| if x.is_finite() { x } else { 0.0 };
        let w = finite(w_rps).clamp(-self.max_turn_rps, self.max_turn_rps);
        let v = finite(v_mps);
        let half = 0.5 * self.wheel_base_m;
        let fastest = (v - w * half).abs().max((v + w * half).abs());
        if fastest > self.max_speed_mps && fastest > 0.0 {
            let k = self.max_speed_mps / fastest;
            (v * k, w * k)
        } else {
            (v, w)
        }
    }

    /// Moves the robot for `dt_s` at the (limited) command, stopping short of walls. A robot
    /// that does not [`fit`](Self::fits) where it is can only turn on the spot.
    pub fn step(
        &self,
        world: &World,
        world_from_robot: &Se2,
        v_mps: f64,
        w_rps: f64,
        dt_s: f64,
    ) -> Motion {
        let (v, w) = self.limit(v_mps, w_rps);
        let dt = if dt_s.is_finite() { dt_s.max(0.0) } else { 0.0 };
        let max_sub_m = 2.0 * margin_m(world);
        let subs = ((v.abs() * dt / max_sub_m).ceil() as usize).max(1);
        let clear_m = self.radius_m + margin_m(world);
        let mut pose = *world_from_robot;
        for k in 1..=subs {
            let next = world_from_robot * arc(v, w, dt * k as f64 / subs as f64);
            if v != 0.0 && !world.disc_is_free(next.translation.vector.into(), clear_m) {
                return Motion {
                    world_from_robot: pose,
                    blocked: true,
                    v_mps: v,
                    w_rps: w,
                };
            }
            pose = next;
        }
        Motion {
            world_from_robot: pose,
            blocked: false,
            v_mps: v,
            w_rps: w,
        }
    }

    /// True where the robot may stand: its disc, with the margin `step` keeps, touches no
    /// cell that is not free.
    pub fn fits(&self, world: &World, world_from_robot: &Se2) -> bool {
        let clear_m = self.radius_m + margin_m(world);
        world.disc_is_free(world_from_robot.translation.vector.into(), clear_m)
    }
}

/// Clearance kept beyond the robot's radius: half of the largest sub-step, an eighth of a cell.
fn margin_m(world: &World) -> f64 {
    0.125 * world.res_m_per_cell()
}

/// The motion of driving at `v` and turning at `w` for `t` seconds, in the robot's frame.
pub fn arc(v: f64, w: f64, t: f64) -> Se2 {
    let th = w * t;
    if th.abs() < 1e-9 {
        return se2(v * t * (0.5 * th).cos(), v * t * (0.5 * th).sin(), th);
    }
    let r = v / w;
    se2(r * th.sin(), r * (1.0 - th.cos()), th)
}

/// How odometry errs. See the module docs for the model.
#[derive(Clone, Debug, PartialEq)]
pub struct OdometryNoise {
    /// Translation noise: standard deviation after one metre, in metres (`m/√m`).
    pub trans_sigma_m_per_sqrt_m: f64,
    /// Rotation noise from turning: standard deviation after one radian (`rad/√rad`).
    pub rot_sigma_rad_per_sqrt_rad: f64,
    /// Heading noise from driving: standard deviation after one metre (`rad/√m`).
    pub rot_sigma_rad_per_sqrt_m: f64,
    /// Systematic scale error of distances (0.01: odometry reads 1% long).
    pub trans_scale_bias: f64,
    /// Systematic heading drift per metre driven (unequal wheels).
    pub yaw_bias_rad_per_m: f64,
}

impl OdometryNoise {
    /// Perfect odometry.
    pub fn none() -> Self {
        Self {
            trans_sigma_m_per_sqrt_m: 0.0,
            rot_sigma_rad_per_sqrt_rad: 0.0,
            rot_sigma_rad_per_sqrt_m: 0.0,
            trans_scale_bias: 0.0,
            yaw_bias_rad_per_m: 0.0,
        }
    }

    /// Wheel odometry of a small indoor robot: 2 cm/√m, 0.03 rad/√rad, 0.01 rad/√m, reading
    /// 0.5% long and curving 0.005 rad/m (0.3° per metre).
    pub fn typical() -> Self {
        Self {
            trans_sigma_m_per_sqrt_m: 0.02,
            rot_sigma_rad_per_sqrt_rad: 0.03,
            rot_sigma_rad_per_sqrt_m: 0.01,
            trans_scale_bias: 0.005,
            yaw_bias_rad_per_m: 0.005,
        }
    }
}

/// Odometry integrated from the true motion with noise; its frame is the start pose.
#[derive(Clone, Debug)]
pub struct Odometry {
    noise: OdometryNoise,
    last_world_from_robot: Se2,
    odom_from_robot: Se2,
}

impl Odometry {
    /// Starts at `world_from_robot`, where `odom_from_robot` is the identity.
    pub fn new(world_from_robot: Se2, noise: OdometryNoise) -> Self {
        Self {
            noise,
            last_world_from_robot: world_from_robot,
            odom_from_robot: Se2::identity(),
        }
    }

    /// The current estimate.
    pub fn odom_from_robot(&self) -> Se2 {
        self.odom_from_robot
    }

    /// Takes in the robot's true new pose and returns the odometry's. Call it at least once
    /// per step: the increment since the last call is treated as one motion.
    pub fn update<R: Rng + ?Sized>(&mut self, world_from_robot: &Se2, rng: &mut R) -> Se2 {
        let rel = self.last_world_from_robot.inverse() * world_from_robot;
        self.last_world_from_robot = *world_from_robot;
        let (dx, dy, dth) = (rel.translation.x, rel.translation.y, rel.rotation.angle());
        // Signed length along the heading, and the direction of travel in the robot frame.
        let length = dx.hypot(dy);
        let (ds, alpha) = if length < 1e-12 {
            (0.0, 0.0)
        } else if dx >= 0.0 {
            (length, dy.atan2(dx))
        } else {
            (-length, (-dy).atan2(-dx))
        };
        let n = &self.noise;
        let ds_noisy = ds * (1.0 + n.trans_scale_bias)
            + gaussian(rng, n.trans_sigma_m_per_sqrt_m * ds.abs().sqrt());
        let rot_sigma = (n.rot_sigma_rad_per_sqrt_rad.powi(2) * dth.abs()
            + n.rot_sigma_rad_per_sqrt_m.powi(2) * ds.abs())
        .sqrt();
        let dth_noisy = dth + n.yaw_bias_rad_per_m * ds.abs() + gaussian(rng, rot_sigma);
        // Travel leaves at half the (noisy) turn, as along an arc.
        let a = alpha + 0.5 * (dth_noisy - dth);
        let step = Se2::new(
            Vector2::new(ds_noisy * a.cos(), ds_noisy * a.sin()),
            dth_noisy,
        );
        self.odom_from_robot *= step;
        self.odom_from_robot
    }
}

#[cfg(test)]
mod tests;
