//! ROS 2 messages ⇄ the engine's grids and transforms, and the TF tree a pose is read from.

use engine::geometry::{Se2, se2, xytheta};
use engine::grid::{GridGeometry, OccupancyGrid};
use ros2::msg::{self, Header, MapMetaData, Point, Pose, Quaternion, Time, Transform, Vector3};
use std::collections::HashMap;

/// A ROS message whose values the agent cannot use.
#[derive(Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ConvertError {
    /// A grid side over the limit.
    #[error("{width}x{height} cells is larger than the limit of {max} on a side")]
    TooLarge {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// The limit.
        max: u32,
    },
    /// The grid's values do not make a grid (size, resolution, origin, cell values).
    #[error("bad grid: {0}")]
    Grid(#[from] engine::grid::GridError),
    /// A pose or transform that is not finite.
    #[error("{0} is not finite")]
    NonFinite(&'static str),
}

fn yaw_of(q: &Quaternion) -> f64 {
    q.yaw()
}

fn finite(what: &'static str, values: &[f64]) -> Result<(), ConvertError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ConvertError::NonFinite(what))
    }
}

/// A pose as an SE(2) transform (z, roll and pitch dropped).
pub fn se2_of_pose(p: &Pose) -> Result<Se2, ConvertError> {
    let o = &p.orientation;
    finite("pose", &[p.position.x, p.position.y, o.x, o.y, o.z, o.w])?;
    Ok(se2(p.position.x, p.position.y, yaw_of(o)))
}

/// A transform as SE(2).
pub fn se2_of_transform(t: &Transform) -> Result<Se2, ConvertError> {
    let (v, q) = (&t.translation, &t.rotation);
    finite("transform", &[v.x, v.y, q.x, q.y, q.z, q.w])?;
    Ok(se2(v.x, v.y, yaw_of(q)))
}

/// SE(2) as a pose.
pub fn pose_of(t: &Se2) -> Pose {
    let (x, y, theta) = xytheta(t);
    Pose {
        position: Point { x, y, z: 0.0 },
        orientation: Quaternion::from_yaw(theta),
    }
}

/// SE(2) as a transform.
pub fn transform_of(t: &Se2) -> Transform {
    let (x, y, theta) = xytheta(t);
    Transform {
        translation: Vector3 { x, y, z: 0.0 },
        rotation: Quaternion::from_yaw(theta),
    }
}

/// A ROS grid as the engine's, refused when a side exceeds `max_side_cells`.
pub fn grid_of(m: &msg::OccupancyGrid, max_side_cells: u32) -> Result<OccupancyGrid, ConvertError> {
    let info = &m.info;
    if info.width > max_side_cells || info.height > max_side_cells {
        return Err(ConvertError::TooLarge {
            width: info.width,
            height: info.height,
            max: max_side_cells,
        });
    }
    let origin = se2_of_pose(&info.origin)?;
    // ROS carries the resolution as float32: 0.05 arrives as 0.0500000007. Its shortest
    // decimal form is what the map's author wrote, and what peers' maps say.
    let resolution = info
        .resolution
        .to_string()
        .parse::<f64>()
        .unwrap_or(f64::from(info.resolution));
    let geometry = GridGeometry::new(info.width, info.height, resolution, origin)?;
    Ok(OccupancyGrid::new(geometry, m.data.clone())?)
}

/// The engine's grid as a ROS grid in `frame_id` at `stamp`.
pub fn grid_msg(grid: &OccupancyGrid, frame_id: &str, stamp: Time) -> msg::OccupancyGrid {
    let g = grid.geometry();
    msg::OccupancyGrid {
        header: Header {
            stamp,
            frame_id: frame_id.to_owned(),
        },
        info: MapMetaData {
            map_load_time: stamp,
            // ROS carries the resolution as float32.
            resolution: g.res_m_per_cell() as f32,
            width: g.width(),
            height: g.height(),
            origin: pose_of(&g.map_from_grid()),
        },
        data: grid.cells().to_vec(),
    }
}

/// Frames within which a pose is looked for: more is a loop or a hostile tree.
const MAX_TF_DEPTH: usize = 32;

/// Most frames kept: a robot has tens; more is someone flooding `/tf`.
pub const MAX_TF_FRAMES: usize = 1024;

/// The latest transform of each child frame (`parent_from_child`), from `/tf` and
/// `/tf_static`. Times are ignored: the agent wants the latest pose, not one at a stamp.
#[derive(Debug, Default, Clone)]
pub struct TfTree {
    parent_of: HashMap<String, (String, Se2)>,
}

impl TfTree {
    /// Takes a transform in; a frame over [`MAX_TF_FRAMES`] is refused (returns false).
    pub fn insert(&mut self, parent: &str, child: &str, parent_from_child: Se2) -> bool {
        if !self.parent_of.contains_key(child) && self.parent_of.len() >= MAX_TF_FRAMES {
            return false;
        }
        self.parent_of
            .insert(child.to_owned(), (parent.to_owned(), parent_from_child));
        true
    }

    /// `root_from_frame`, walking up from `frame` to `root` (e.g. `map` ← `odom` ←
    /// `base_link`), if the tree joins them.
    pub fn lookup(&self, root: &str, frame: &str) -> Option<Se2> {
        let mut root_from = Se2::identity();
        let mut at = frame;
        for _ in 0..MAX_TF_DEPTH {
            if at == root {
                return Some(root_from);
            }
            let (parent, parent_from_at) = self.parent_of.get(at)?;
            root_from = parent_from_at * root_from;
            at = parent;
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use engine::grid::{FREE, OCCUPIED, UNKNOWN};

    #[test]
    fn grids_survive_the_round_trip() {
        let geometry = GridGeometry::new(3, 2, 0.05, se2(-1.0, 2.0, 0.3)).unwrap();
        let grid =
            OccupancyGrid::new(geometry, vec![UNKNOWN, FREE, OCCUPIED, 50, FREE, UNKNOWN]).unwrap();
        let m = grid_msg(&grid, "map", Time::default());
        let back = grid_of(&m, 100).unwrap();
        assert_eq!(back.cells(), grid.cells());
        let (x, y, th) = xytheta(&back.geometry().map_from_grid());
        assert!((x + 1.0).abs() < 1e-9 && (y - 2.0).abs() < 1e-9 && (th - 0.3).abs() < 1e-9);
        assert_eq!(back.geometry().res_m_per_cell(), 0.05);
    }

    #[test]
    fn bad_grids_are_refused() {
        let geometry = GridGeometry::new(2, 1, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let grid = OccupancyGrid::new(geometry, vec![FREE, FREE]).unwrap();
        let good = grid_msg(&grid, "map", Time::default());
        let mut short = good.clone();
        short.data.pop();
        assert!(matches!(grid_of(&short, 100), Err(ConvertError::Grid(_))));
        let mut value = good.clone();
        value.data[0] = 101;
        assert!(matches!(grid_of(&value, 100), Err(ConvertError::Grid(_))));
        let mut nan = good.clone();
        nan.info.origin.position.x = f64::NAN;
        assert_eq!(grid_of(&nan, 100), Err(ConvertError::NonFinite("pose")));
        let mut huge = good.clone();
        huge.info.width = 20_001;
        assert!(matches!(
            grid_of(&huge, 20_000),
            Err(ConvertError::TooLarge { .. })
        ));
        let mut zero = good;
        zero.info.resolution = 0.0;
        assert!(grid_of(&zero, 100).is_err());
    }

    #[test]
    fn the_tree_composes_map_odom_base() {
        let mut tf = TfTree::default();
        assert!(tf.insert("map", "odom", se2(1.0, 0.0, std::f64::consts::FRAC_PI_2)));
        assert!(tf.insert("odom", "base_link", se2(2.0, 0.0, 0.0)));
        let (x, y, th) = xytheta(&tf.lookup("map", "base_link").unwrap());
        assert!((x - 1.0).abs() < 1e-9 && (y - 2.0).abs() < 1e-9);
        assert!((th - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        assert!(tf.lookup("map", "laser").is_none());
        // A loop ends the walk instead of spinning.
        tf.insert("base_link", "map", se2(0.0, 0.0, 0.0));
        assert!(tf.lookup("world", "odom").is_none());
    }

    #[test]
    fn the_tree_has_a_size_limit() {
        let mut tf = TfTree::default();
        for i in 0..MAX_TF_FRAMES {
            assert!(tf.insert("map", &format!("f{i}"), se2(0.0, 0.0, 0.0)));
        }
        assert!(!tf.insert("map", "one_more", se2(0.0, 0.0, 0.0)));
        // Updating a frame already held is always fine.
        assert!(tf.insert("map", "f0", se2(1.0, 0.0, 0.0)));
    }
}
