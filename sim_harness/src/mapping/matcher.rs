//! Scan-to-map matching: the pose near the odometry's prediction that best explains a scan.
//!
//! Odometry drifts without bound; matching each scan against the robot's own map before
//! inserting it keeps the drift to what builds up while exploring new ground (there is no loop
//! closure here: that is the merge engine's job across robots).
//!
//! **Field.** Only the part of the map the scan can reach under the search window is read:
//! the bounding box of the predicted hit points, grown by the window's translation, by the
//! farthest point's swing under the window's rotation, and by the field's reach. Every cell
//! there more likely occupied than free splats a Gaussian `exp(-d²/2σ²)` (exact Euclidean
//! distance between cell centres, kept by maximum) out to `3σ`: a likelihood field, up to 1 on
//! walls, 0 far from them and on unknown cells.
//!
//! **Surface weights.** Each wall cell's Gaussian peaks at its hit count over the most hits of
//! any wall cell within [`MatchOptions::surface_radius_cells`]. Range noise spreads the hits on
//! a wall over a band two or three cells thick (hits land behind the surface as often as in
//! front of it, and the cells behind are never crossed by a beam to clear them), and every cell
//! of that band is "more likely occupied". With equal peaks the field is flat across the band
//! and a match can slide across it: each scan's heading then wanders by a few tenths of a
//! degree, and every insertion bakes that into the map. The hit counts peak where the surface
//! really is, so the field does too. On twelve 120 s drives through generated offices (X4
//! noise, typical odometry), the RMS pose error fell from 0.039 m / 0.26° to 0.010 m / 0.09°.
//!
//! **Facing walls.** A wall cell enters the field only if the map saw free the cell
//! [`MatchOptions::facing_cells`] in front of it towards the sensor. A robot that mapped a
//! 15 cm partition from one room and drives round into the next sees the partition's other
//! surface, three cells from the mapped one; with the mapped surface in the field, the match is
//! pulled by the wall's thickness until the new surface is mapped, and each room entered that
//! way bakes a few centimetres into the map. It also thins a range-noise band to the cells the
//! sensor sees first. Over demo seeds 1-12 (4 robots, 240 s) the robots' mean RMS pose error
//! fell from 0.083 m to 0.073 m (0.078 m to 0.063 m leaving out seed 10, where two robots
//! still drift 0.3-0.4 m).
//!
//! **Search.** The score of a pose is the mean field value under the scan's hit points (a
//! subsample, at most one point per cell and at most [`MatchOptions::max_points`]). Coarse: every
//! rotation on a grid of [`MatchOptions::coarse_step_rad`] across the angular window, and for
//! each every whole-cell translation across the linear window, the points read at their nearest
//! cell (a rotation costs one transform of the points; a translation only integer offsets).
//! Fine: the best few coarse poses are refined by pattern search on the bilinearly interpolated
//! field, halving the steps down to 1/16 cell and a matching angle, inside the window. The best
//! refined pose wins; ties keep the earlier candidate, so the result is deterministic.
//!
//! **Refusal.** The prediction is kept (and the reason given) when the scan has fewer than
//! [`MatchOptions::min_hits`] usable hits, when the window holds fewer than
//! [`MatchOptions::min_map_walls`] wall cells (a young map, or one that has not seen this place),
//! or when the best score is below [`MatchOptions::min_score`].

use super::LocalMap;
use super::MappingError;
use crate::lidar::Scan;
use engine::geometry::{Se2, floor_i64, wrap_angle};
use nalgebra::Vector2;

/// Search window, field shape and acceptance thresholds.
#[derive(Clone, Debug, PartialEq)]
pub struct MatchOptions {
    /// Translations searched: `±window_m` along x and y around the prediction.
    pub window_m: f64,
    /// Rotations searched: `±window_rad` around the predicted heading.
    pub window_rad: f64,
    /// Angular step of the coarse search.
    pub coarse_step_rad: f64,
    /// Fall-off of the likelihood field away from a wall (Gaussian sigma).
    pub sigma_m: f64,
    /// Hit points scored at most (an even subsample of the one-per-cell points).
    pub max_points: usize,
    /// Hits farther than this are not scored: a lidar's range noise grows with the range
    /// (1% for the X4), and far points pull the match more than they inform it.
    pub max_range_m: f64,
    /// Fewer usable hits than this: keep the prediction.
    pub min_hits: usize,
    /// Fewer wall cells than this in the searched part of the map: keep the prediction.
    pub min_map_walls: usize,
    /// A best mean field value below this (0..=1): keep the prediction.
    pub min_score: f64,
    /// Coarse poses refined.
    pub candidates: usize,
    /// A wall cell's peak in the field is its hit count over the most hits of any wall cell
    /// within this many cells (a square); 0: every wall cell peaks at 1. See the module docs.
    pub surface_radius_cells: u32,
    /// A wall cell is in the field only if the map saw free the cell this many cells in front
    /// of it towards the sensor: walls seen from the other side (a partition's far surface)
    /// are left out. 0: every wall cell. See the module docs.
    pub facing_cells: f64,
    /// Cost of moving away from the prediction, per square metre, subtracted from the score.
    pub translation_weight_per_m2: f64,
    /// Cost of turning away from the prediction, per square radian.
    pub rotation_weight_per_rad2: f64,
}

impl Default for MatchOptions {
    /// ±0.25 m and ±5° in 1° coarse steps; σ = 7.5 cm (1.5 cells of 5 cm); up to 360 points
    /// (a whole X4 scan: 200 left the demo's robots a few centimetres worse) within 12 m; at
    /// least 30 hits, 50 wall cells and a mean score of 0.35; three candidates refined;
    /// surface weights over the 3 x 3 cells around each wall cell (radius 1: radii 2 and 3
    /// did worse on the drives of the module docs, 0.015 m and 0.078 m RMS); a prior of 0.5
    /// per m² and per rad²: a tie-breaker towards odometry along a corridor with no cue, too
    /// weak to pull a well-constrained match (about 1 mm at 20 cm off).
    fn default() -> Self {
        Self {
            window_m: 0.25,
            window_rad: 5f64.to_radians(),
            coarse_step_rad: 1f64.to_radians(),
            sigma_m: 0.075,
            max_points: 360,
            max_range_m: 12.0,
            min_hits: 30,
            min_map_walls: 50,
            min_score: 0.35,
            candidates: 3,
            surface_radius_cells: 1,
            facing_cells: 2.0,
            translation_weight_per_m2: 0.5,
            rotation_weight_per_rad2: 0.5,
        }
    }
}

/// Whether a match was used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatchVerdict {
    /// The matched pose replaces the prediction.
    Accepted,
    /// Too few usable hits in the scan.
    TooFewHits,
    /// Too few walls in the searched part of the map.
    MapTooYoung,
    /// Nothing in the window explains the scan well enough.
    ScoreTooLow,
    /// The prediction itself is not finite.
    BadPrediction,
}

/// What a match found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchResult {
    /// The pose to use: the match when accepted, else the prediction.
    pub map_from_sensor: Se2,
    /// Mean field value of the best pose found (0 when not searched).
    pub score: f64,
    /// Mean field value at the prediction (0 when not searched).
    pub predicted_score: f64,
    /// Whether the match was used, and if not why.
    pub verdict: MatchVerdict,
}

/// Matches scans against a [`LocalMap`]; holds only its options (no state between scans).
#[derive(Clone, Debug)]
pub struct ScanMatcher {
    options: MatchOptions,
}

/// The likelihood field over a window of the map, in cells relative to the window's corner.
struct Field {
    col0: i64,
    row0: i64,
    width: usize,
    height: usize,
    values: Vec<f32>,
}

impl Field {
    /// Value of a cell; zero outside.
    #[inline]
    fn cell(&self, c: i64, r: i64) -> f32 {
        engine::grid::cell_or_zero(&self.values, self.width, self.height, c, r)
    }

    /// Bilinear between cell centres (inlined: the refinement reads it for every point of
    /// every step).
    #[inline]
    fn interpolate(&self, x: f64, y: f64) -> f64 {
        engine::grid::bilinear_sized(&self.values, self.width, self.height, x, y)
    }
}

/// A pose in the search: sensor position in field cells and heading.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Pose {
    x: f64,
    y: f64,
    yaw: f64,
}

impl ScanMatcher {
    /// A matcher; fails on options that make no sense.
    pub fn new(options: MatchOptions) -> Result<Self, MappingError> {
        let o = &options;
        let ok = o.window_m.is_finite()
            && o.window_m >= 0.0
            && o.window_m <= 5.0
            && o.window_rad.is_finite()
            && (0.0..=std::f64::consts::PI).contains(&o.window_rad)
            && o.coarse_step_rad.is_finite()
            && o.coarse_step_rad >= 1e-3
            && o.sigma_m.is_finite()
            && o.sigma_m > 0.0
            && o.sigma_m <= 1.0
            && o.max_points > 0
            && o.min_score.is_finite()
            && o.candidates > 0
            && o.surface_radius_cells <= 8
            && o.translation_weight_per_m2.is_finite()
            && o.translation_weight_per_m2 >= 0.0
            && o.rotation_weight_per_rad2.is_finite()
            && o.rotation_weight_per_rad2 >= 0.0;
        if !ok {
            return Err(MappingError::BadOption(format!("bad match options: {o:?}")));
        }
        Ok(Self { options })
    }

    /// The options it was built with.
    pub fn options(&self) -> &MatchOptions {
        &self.options
    }

    /// The pose of the sensor that best explains `scan` on `map`, searched around
    /// `predicted_map_from_sensor`; the prediction itself when the match is refused.
    pub fn match_scan(
        &self,
        map: &LocalMap,
        predicted_map_from_sensor: &Se2,
        scan: &Scan,
    ) -> MatchResult {
        let o = &self.options;
        let keep = |verdict, score, predicted_score| MatchResult {
            map_from_sensor: *predicted_map_from_sensor,
            score,
            predicted_score,
            verdict,
        };
        let res = map.res_m_per_cell();
        let t = predicted_map_from_sensor.translation.vector;
        let yaw0 = predicted_map_from_sensor.rotation.angle();
        let limit = super::local_map::MAX_ABS_SENSOR_CELLS;
        let sane = |v: f64| v.is_finite() && (v / res).abs() <= limit;
        if !(sane(t.x) && sane(t.y) && yaw0.is_finite()) {
            return keep(MatchVerdict::BadPrediction, 0.0, 0.0);
        }
        let points = scan_points(
            scan,
            res,
            map.options().max_range_m.min(o.max_range_m),
            o.max_points,
        );
        if points.len() < o.min_hits.max(1) {
            return keep(MatchVerdict::TooFewHits, 0.0, 0.0);
        }
        let (field, walls) = self.field(map, &points, t, yaw0);
        if walls < o.min_map_walls.max(1) {
            return keep(MatchVerdict::MapTooYoung, 0.0, 0.0);
        }
        let start = Pose {
            x: t.x / res - field.col0 as f64,
            y: t.y / res - field.row0 as f64,
            yaw: yaw0,
        };
        let predicted_score = score(&field, &points, start);
        let window_cells = o.window_m / res;
        let prior = Prior {
            start,
            res,
            per_m2: o.translation_weight_per_m2,
            per_rad2: o.rotation_weight_per_rad2,
        };
        let mut best = (start, predicted_score);
        for candidate in self.coarse(&field, &points, &prior, window_cells) {
            let refined = self.refine(&field, &points, candidate, &prior, window_cells);
            if refined.1 > best.1 {
                best = refined;
            }
        }
        let pose = best.0;
        let best_score = score(&field, &points, pose);
        if best_score < o.min_score {
            return keep(MatchVerdict::ScoreTooLow, best_score, predicted_score);
        }
        let map_from_sensor = Se2::new(
            Vector2::new(
                (pose.x + field.col0 as f64) * res,
                (pose.y + field.row0 as f64) * res,
            ),
            wrap_angle(pose.yaw),
        );
        MatchResult {
            map_from_sensor,
            score: best_score,
            predicted_score,
            verdict: MatchVerdict::Accepted,
        }
    }

    /// The likelihood field over the part of `map` the search can reach, and how many wall
    /// cells it holds.
    fn field(
        &self,
        map: &LocalMap,
        points: &[Vector2<f64>],
        t: Vector2<f64>,
        yaw: f64,
    ) -> (Field, usize) {
        let o = &self.options;
        let res = map.res_m_per_cell();
        let sigma = o.sigma_m / res;
        let reach = (3.0 * sigma).ceil() as i64;
        let centre = Vector2::new(t.x / res, t.y / res);
        let rot = nalgebra::Rotation2::new(yaw);
        let (mut lo, mut hi) = (centre, centre);
        let mut far: f64 = 0.0;
        for p in points {
            let q = centre + rot * p;
            lo = lo.inf(&q);
            hi = hi.sup(&q);
            far = far.max(p.norm());
        }
        let margin = o.window_m / res
            + far * o.window_rad.min(std::f64::consts::FRAC_PI_2).sin()
            + reach as f64
            + 2.0;
        let col0 = (lo.x - margin).floor() as i64;
        let row0 = (lo.y - margin).floor() as i64;
        // Points lie within max_range of the sensor, so the window is bounded by the options.
        let width = ((hi.x + margin).ceil() as i64 - col0).max(1) as usize;
        let height = ((hi.y + margin).ceil() as i64 - row0).max(1) as usize;
        // Hits of the cells more likely occupied than free (0 elsewhere), and which cells are
        // more likely free, in one pass over the window; wall cells are a small share of it,
        // and the stages below visit them alone.
        let mut cells = map.read_window(col0, row0, width, height, (0u16, false), |l, h| {
            if l > 0 { (h.max(1), false) } else { (0, l < 0) }
        });
        let mut walls = wall_cells(&cells);
        if o.facing_cells > 0.0 {
            facing_the_sensor(
                &mut cells,
                &mut walls,
                width,
                centre - Vector2::new(col0 as f64, row0 as f64),
                o.facing_cells,
            );
        }
        let weights = surface_weights(&cells, &walls, width, o.surface_radius_cells);
        let mut values = vec![0f32; width * height];
        let kernel: Vec<(i64, i64, f32)> = (-reach..=reach)
            .flat_map(|dr| (-reach..=reach).map(move |dc| (dc, dr)))
            .filter_map(|(dc, dr)| {
                let d2 = (dc * dc + dr * dr) as f64;
                (d2 <= (reach * reach) as f64)
                    .then(|| (dc, dr, (-d2 / (2.0 * sigma * sigma)).exp() as f32))
            })
            .collect();
        for (&i, &w) in walls.iter().zip(&weights) {
            let (c, r) = ((i % width) as i64, (i / width) as i64);
            for &(dc, dr, k) in &kernel {
                let (cc, rr) = (c + dc, r + dr);
                if cc < 0 || rr < 0 || cc >= width as i64 || rr >= height as i64 {
                    continue;
                }
                if let Some(v) = values.get_mut(rr as usize * width + cc as usize) {
                    *v = v.max(w * k);
                }
            }
        }
        let field = Field {
            col0,
            row0,
            width,
            height,
            values,
        };
        (field, walls.len())
    }

    /// The best whole-cell pose per coarse rotation, best `candidates` of them first.
    fn coarse(
        &self,
        field: &Field,
        points: &[Vector2<f64>],
        prior: &Prior,
        window_cells: f64,
    ) -> Vec<Pose> {
        let o = &self.options;
        let start = prior.start;
        let steps = (o.window_rad / o.coarse_step_rad).ceil() as i64;
        let span = window_cells.floor() as i64;
        let mut per_angle: Vec<(Pose, f64)> = Vec::new();
        let mut rotated = Vec::with_capacity(points.len());
        let mut linear: Vec<usize> = Vec::with_capacity(points.len());
        for k in -steps..=steps {
            let yaw = start.yaw + (k as f64 * o.coarse_step_rad).clamp(-o.window_rad, o.window_rad);
            let rot = nalgebra::Rotation2::new(yaw);
            // A whole-cell shift moves every point's cell by the same whole cells: one
            // transform per angle, integer offsets for the translations.
            rotated.clear();
            rotated.extend(points.iter().map(|p| {
                let q = rot * p + Vector2::new(start.x, start.y);
                (floor_i64(q.x), floor_i64(q.y))
            }));
            // The field's margin keeps every shifted point on it, so each point's cell is a
            // linear index plus the shift's; a point that could leave it (only with a window
            // wider than the margin allows) sends the whole angle down the checked path.
            let (w, h) = (field.width as i64, field.height as i64);
            let on_field =
                |&(c, r): &(i64, i64)| c >= span && r >= span && c < w - span && r < h - span;
            linear.clear();
            if rotated.iter().all(on_field) {
                linear.extend(rotated.iter().map(|&(c, r)| (r * w + c) as usize));
            }
            let mut best: Option<(Pose, f64)> = None;
            for dy in -span..=span {
                for dx in -span..=span {
                    let (ox, oy) = (dx as f64, dy as f64);
                    let sum: f32 = if linear.is_empty() {
                        rotated
                            .iter()
                            .map(|&(c, r)| field.cell(c.saturating_add(dx), r.saturating_add(dy)))
                            .sum()
                    } else {
                        let shift = dy * w + dx;
                        linear
                            .iter()
                            .map(|&i| {
                                let k = (i as i64 + shift) as usize;
                                field.values.get(k).copied().unwrap_or(0.0)
                            })
                            .sum()
                    };
                    let pose = Pose {
                        x: start.x + ox,
                        y: start.y + oy,
                        yaw,
                    };
                    let s = f64::from(sum) / points.len() as f64 - prior.cost(pose);
                    if best.is_none_or(|(_, b)| s > b) {
                        best = Some((pose, s));
                    }
                }
            }
            per_angle.extend(best);
        }
        // Stable: equal scores keep the lower angle first.
        per_angle.sort_by(|a, b| b.1.total_cmp(&a.1));
        per_angle
            .into_iter()
            .take(o.candidates)
            .map(|(p, _)| p)
            .collect()
    }

    /// Pattern search from `from` on the interpolated field, kept inside the window.
    fn refine(
        &self,
        field: &Field,
        points: &[Vector2<f64>],
        from: Pose,
        prior: &Prior,
        window_cells: f64,
    ) -> (Pose, f64) {
        let o = &self.options;
        let start = prior.start;
        let inside = |p: &Pose| {
            (p.x - start.x).abs() <= window_cells
                && (p.y - start.y).abs() <= window_cells
                && wrap_angle(p.yaw - start.yaw).abs() <= o.window_rad
        };
        let mut pose = from;
        let mut best = score(field, points, pose) - prior.cost(pose);
        // Half a cell, and the rotation that moves a point at 5 m (100 cells) by half a cell.
        let (mut step_xy, mut step_yaw) = (0.5, 0.5 / 100.0);
        let mut rotated: Vec<Vector2<f64>> = Vec::with_capacity(points.len());
        let mut rotated_yaw: Option<f64> = None;
        for _ in 0..200 {
            if step_xy < 1.0 / 16.0 {
                break;
            }
            let tries = [
                Pose {
                    x: pose.x + step_xy,
                    ..pose
                },
                Pose {
                    x: pose.x - step_xy,
                    ..pose
                },
                Pose {
                    y: pose.y + step_xy,
                    ..pose
                },
                Pose {
                    y: pose.y - step_xy,
                    ..pose
                },
                Pose {
                    yaw: pose.yaw + step_yaw,
                    ..pose
                },
                Pose {
                    yaw: pose.yaw - step_yaw,
                    ..pose
                },
            ];
            // The four translations share the current heading: rotate the points once.
            if rotated_yaw != Some(pose.yaw) {
                let rot = nalgebra::Rotation2::new(pose.yaw);
                rotated.clear();
                rotated.extend(points.iter().map(|p| rot * p));
                rotated_yaw = Some(pose.yaw);
            }
            let mut moved = false;
            for p in tries.iter().filter(|p| inside(p)) {
                let fit = if rotated_yaw == Some(p.yaw) {
                    score_rotated(field, rotated.iter().copied(), p.x, p.y)
                } else {
                    score(field, points, *p)
                };
                let s = fit - prior.cost(*p);
                if s > best {
                    (pose, best, moved) = (*p, s, true);
                }
            }
            if !moved {
                step_xy *= 0.5;
                step_yaw *= 0.5;
            }
        }
        (pose, best)
    }
}

/// The cost of a pose's distance from the prediction.
struct Prior {
    start: Pose,
    res: f64,
    per_m2: f64,
    per_rad2: f64,
}

impl Prior {
    fn cost(&self, p: Pose) -> f64 {
        let d2 =
            ((p.x - self.start.x).powi(2) + (p.y - self.start.y).powi(2)) * self.res * self.res;
        self.per_m2 * d2 + self.per_rad2 * wrap_angle(p.yaw - self.start.yaw).powi(2)
    }
}

/// The window the field is built from: per cell, its hits if it is more likely occupied than
/// free (0 elsewhere), and whether it is more likely free.
type WindowCell = (u16, bool);

/// Indices of the wall cells (hits > 0), in window order.
fn wall_cells(cells: &[WindowCell]) -> Vec<usize> {
    cells
        .iter()
        .enumerate()
        .filter(|(_, c)| c.0 > 0)
        .map(|(i, _)| i)
        .collect()
}

/// Each wall cell's peak in the likelihood field (one per entry of `walls`): its hits over the
/// most hits of any cell within `radius` cells (a square window, clipped to the grid); 1 on
/// every wall cell when `radius` is 0.
fn surface_weights(cells: &[WindowCell], walls: &[usize], width: usize, radius: u32) -> Vec<f32> {
    if radius == 0 {
        return vec![1.0; walls.len()];
    }
    let height = cells.len() / width.max(1);
    let r = radius as usize;
    walls
        .iter()
        .map(|&i| {
            let h = cells[i].0;
            let (c, row) = (i % width, i / width);
            let (c0, c1) = (c.saturating_sub(r), (c + r + 1).min(width));
            let most = (row.saturating_sub(r)..(row + r + 1).min(height))
                .filter_map(|rr| {
                    let span = cells.get(rr * width + c0..rr * width + c1)?;
                    span.iter().map(|c| c.0).max()
                })
                .max()
                .unwrap_or(h);
            f32::from(h) / f32::from(most.max(h))
        })
        .collect()
}

/// Leaves out the wall cells whose side towards the sensor at `sensor` (window cells) the map
/// never saw free `ahead` cells in front of them (zeroes their hits and drops them from
/// `walls`): the far surface of a partition the robot mapped from the room it has just left.
/// A scan from the new room hits the near surface, three cells from the far one, and a field
/// that also peaked on the far surface would pull the match by the wall's thickness until the
/// near one is mapped.
fn facing_the_sensor(
    cells: &mut [WindowCell],
    walls: &mut Vec<usize>,
    width: usize,
    sensor: Vector2<f64>,
    ahead: f64,
) {
    let height = cells.len() / width.max(1);
    walls.retain(|&i| {
        let at = Vector2::new((i % width) as f64 + 0.5, (i / width) as f64 + 0.5);
        let Some(towards) = (sensor - at).try_normalize(1e-9) else {
            return true;
        };
        let q = at + ahead * towards;
        // Inside (which NaN is not), the casts are floors.
        if !(q.x >= 0.0 && q.y >= 0.0 && q.x < width as f64 && q.y < height as f64) {
            return true;
        }
        let facing = cells[q.y as usize * width + q.x as usize].1;
        if !facing {
            cells[i].0 = 0;
        }
        facing
    });
}

/// Mean interpolated field value under the points at `pose`.
fn score(field: &Field, points: &[Vector2<f64>], pose: Pose) -> f64 {
    let rot = nalgebra::Rotation2::new(pose.yaw);
    score_rotated(field, points.iter().map(|p| rot * p), pose.x, pose.y)
}

/// Mean interpolated field value under points already rotated to the pose's heading, with the
/// sensor at `(x, y)`: what [`score`] computes, for points rotated once and scored at several
/// translations.
fn score_rotated(
    field: &Field,
    rotated: impl ExactSizeIterator<Item = Vector2<f64>>,
    x: f64,
    y: f64,
) -> f64 {
    let n = rotated.len().max(1) as f64;
    let sum: f64 = rotated.map(|q| field.interpolate(x + q.x, y + q.y)).sum();
    sum / n
}

/// The scan's usable hits in the sensor frame, in cells: finite, within range, at most one per
/// cell (consecutive duplicates dropped), then evenly thinned to `max_points`.
fn scan_points(scan: &Scan, res: f64, max_range_m: f64, max_points: usize) -> Vec<Vector2<f64>> {
    let mut points: Vec<Vector2<f64>> = Vec::new();
    for (a, r) in scan.hits() {
        if !(a.is_finite() && r.is_finite() && r >= 0.0 && r <= max_range_m) {
            continue;
        }
        let p = Vector2::new(r * a.cos(), r * a.sin()) / res;
        if points.last().is_none_or(|q| (q - p).norm() >= 1.0) {
            points.push(p);
        }
    }
    if points.len() > max_points {
        let n = points.len();
        points = (0..max_points)
            .filter_map(|i| points.get(i * n / max_points).copied())
            .collect();
    }
    points
}

#[cfg(test)]
mod tests {
    use super::{facing_the_sensor, surface_weights, wall_cells};
    use nalgebra::Vector2;

    #[test]
    fn a_wall_seen_from_the_other_side_is_left_out_of_the_field() {
        // A 10 x 5 window: a wall three cells thick in columns 4..7, mapped from the right
        // (hits on its surface in column 6, free cells right of it); the rest unknown.
        let (w, h) = (10, 5);
        let mut cells = vec![(0u16, false); w * h];
        for r in 0..h {
            cells[r * w + 6].0 = 3;
            for c in 7..w {
                cells[r * w + c].1 = true;
            }
        }
        let walls = wall_cells(&cells);
        assert_eq!(walls.len(), h);
        // From the right, where it was seen from: every wall cell stays.
        let (mut seen, mut seen_walls) = (cells.clone(), walls.clone());
        facing_the_sensor(&mut seen, &mut seen_walls, w, Vector2::new(9.5, 2.5), 2.0);
        assert_eq!((&seen, &seen_walls), (&cells, &walls));
        // From the left (the robot went round into the room on the other side): the surface
        // faces away from it, and the match must not be pulled onto it.
        let (mut other, mut other_walls) = (cells.clone(), walls.clone());
        facing_the_sensor(&mut other, &mut other_walls, w, Vector2::new(0.5, 2.5), 2.0);
        assert!(other_walls.is_empty(), "{other_walls:?}");
        assert!(other.iter().all(|c| c.0 == 0), "{other:?}");
    }

    #[test]
    fn surface_weights_peak_at_the_most_hit_cell_of_each_neighbourhood() {
        // Two rows: a band across a wall (3, 9, 4 hits) and, four cells off, a lone wall cell
        // with 2 hits that no busier cell is near.
        #[rustfmt::skip]
        let hits = [
            0, 3, 9, 4, 0, 0, 0, 2,
            0, 0, 1, 0, 0, 0, 0, 0,
        ];
        let cells: Vec<(u16, bool)> = hits.iter().map(|&h| (h, h == 0)).collect();
        let walls = wall_cells(&cells);
        assert_eq!(walls, [1, 2, 3, 7, 10]);
        let w = surface_weights(&cells, &walls, 8, 1);
        let expect = [3.0 / 9.0, 1.0, 4.0 / 9.0, 1.0, 1.0 / 9.0];
        for (i, (got, want)) in w.iter().zip(expect).enumerate() {
            assert!((got - want).abs() < 1e-6, "wall {i}: {got} against {want}");
        }
        // Radius 0: every wall cell peaks at 1, as a field of equal walls.
        assert_eq!(surface_weights(&cells, &walls, 8, 0), [1.0; 5]);
        // A radius past the grid's edges clips to it.
        let wide = surface_weights(&cells, &walls, 8, 8);
        assert!((wide[3] - 2.0 / 9.0).abs() < 1e-6);
    }
}
