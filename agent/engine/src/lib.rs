//! The merge engine and the types it works on: occupancy grids, SE(2) geometry, feature
//! extraction, pairwise alignment, verification, global correction and composition (the
//! stages of `DESIGN.md`).
//!
//! Layout:
//! - [`geometry`]: SE(2) transforms named `a_from_b`, and angle helpers.
//! - [`grid`]: [`OccupancyGrid`] (ROS values, row 0 at the lowest y), its [`GridGeometry`],
//!   views, nearest resampling into another frame and rendering to 8-bit grey.
//! - [`features`], [`matching`], [`ransac`]: ORB on a wall-only image, one-to-one matches,
//!   rigid SE(2) fits (stages 1 to 4a).
//! - [`orientation`], [`correlative`]: rotation windows from wall directions and the
//!   branch-and-bound search over translations (stage 4b).
//! - [`fields`], [`verify`]: per-grid distance and score fields, wall points with their free
//!   sides; wall agreement, conflicts and overlap (stage 5).
//! - [`align`]: one pair, from candidates to a verdict that is the same whether a placement
//!   came from a search or from a prior (stages 3 to 6).
//! - [`posegraph`]: cycle checks and the robust SE(2) solve over all links (stage 7).
//! - [`merge`]: every pair of a set of maps, probation, chains checked against direct
//!   evidence, and the global solve, whose placements each link's walls must not contradict
//!   (stages 7 and 8).
//! - [`warp`], [`bend`]: maps that bend: a smooth warp over a lattice of pieces, and the
//!   correction of each placed map's pieces against the placed maps it overlaps (stage 7
//!   done where the error is).
//! - [`compose`]: log-odds fusion into one grid (rigid or through a warp), and the
//!   incremental `Compositor` (stage 9).
//!
//! This crate is pure and synchronous: no tokio, no zenoh, no file or network I/O, and time is
//! an argument. The test command checks that `cargo tree -p engine -e normal` lists neither tokio
//! nor zenoh. Its types carry no serde derives; the wire and file formats convert at the edge.
//!
//! ```
//! use engine::geometry::se2;
//! use engine::grid::{GridGeometry, OccupancyGrid, FREE, OCCUPIED};
//!
//! let geometry = GridGeometry::new(100, 80, 0.05, se2(-2.0, -1.0, 0.0))?;
//! let mut grid = OccupancyGrid::filled(geometry, FREE);
//! grid.set(10, 20, OCCUPIED);
//! let centre = grid.geometry().cell_centre_m(10, 20);
//! assert!((centre.x + 1.475).abs() < 1e-9 && (centre.y - 0.025).abs() < 1e-9);
//! assert_eq!(grid.value_at(centre), Some(OCCUPIED));
//! # Ok::<(), engine::grid::GridError>(())
//! ```

pub mod align;
pub mod bend;
pub mod compose;
pub mod correlative;
pub mod features;
pub mod fields;
pub mod geometry;
pub mod grid;
pub mod matching;
pub mod merge;
pub mod orientation;
mod parallel;
pub mod posegraph;
pub mod ransac;
pub mod verify;
pub mod warp;

pub use geometry::Se2;
pub use grid::{GridGeometry, OccupancyGrid};
