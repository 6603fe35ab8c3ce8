//! Where the local map comes from: a [`MapSource`] gives the robot's own grid (and pose, when
//! it knows one), in its own map frame.
//!
//! - [`FileSource`]: a map_server pair on disk, re-read when it changes (a robot running
//!   gmapping or slam_toolbox with a periodic map saver).
//! - [`ChannelSource`]: grids and poses pushed from the same process (the simulator).
//! - [`crate::ros2_node::Ros2Source`]: the robot's ROS 2 `/map` and pose (TF or a
//!   `PoseStamped`), over Zenoh in rmw_zenoh's format.

use crate::mapfile::{self, LoadOptions, MapFileError};
use engine::geometry::Se2;
use engine::grid::OccupancyGrid;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

/// What changed since the last poll.
#[derive(Debug, Default)]
pub struct LocalUpdate {
    /// A new grid.
    pub grid: Option<OccupancyGrid>,
    /// A new pose: `map_from_robot` and the covariance of (x, y, theta), row-major.
    pub pose: Option<(Se2, [f64; 9])>,
}

/// A source of the robot's own map. Polled by the runtime at its tick rate; must not block
/// for long.
pub trait MapSource: Send + 'static {
    /// What changed since the last poll. `now` is the runtime's monotonic time.
    fn poll(&mut self, now: Duration) -> Result<LocalUpdate, MapFileError>;
}

impl MapSource for Box<dyn MapSource> {
    fn poll(&mut self, now: Duration) -> Result<LocalUpdate, MapFileError> {
        (**self).poll(now)
    }
}

/// A map_server file pair, re-read when its YAML or image changes (size or modification time).
///
/// Map savers rewrite files in place, so a read can catch a half-written image: such a read
/// fails, the old grid stays, and the file is read again at the next check.
#[derive(Debug)]
pub struct FileSource {
    path: PathBuf,
    options: LoadOptions,
    check_every: Duration,
    checked_at: Option<Duration>,
    loaded: Option<Stamp>,
}

type Stamp = Vec<(u64, Option<SystemTime>)>;

impl FileSource {
    /// Watches `path` (a `.yaml`, or a bare image with `options.bare`), checking every
    /// `check_every`.
    pub fn new(path: &Path, options: LoadOptions, check_every: Duration) -> Self {
        Self {
            path: path.to_owned(),
            options,
            check_every,
            checked_at: None,
            loaded: None,
        }
    }

    /// The file watched.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn stamp(&self) -> Stamp {
        let mut files = vec![self.path.clone()];
        if let Ok(text) = std::fs::read_to_string(&self.path) {
            if let Ok(yaml) = mapfile::MapYaml::parse(&text) {
                let dir = self.path.parent().unwrap_or_else(|| Path::new("."));
                files.push(dir.join(&yaml.image));
            }
        }
        files
            .iter()
            .map(|f| std::fs::metadata(f).map_or((0, None), |m| (m.len(), m.modified().ok())))
            .collect()
    }
}

impl MapSource for FileSource {
    fn poll(&mut self, now: Duration) -> Result<LocalUpdate, MapFileError> {
        if self
            .checked_at
            .is_some_and(|t| now.saturating_sub(t) < self.check_every)
        {
            return Ok(LocalUpdate::default());
        }
        self.checked_at = Some(now);
        let stamp = self.stamp();
        if self.loaded.as_ref() == Some(&stamp) {
            return Ok(LocalUpdate::default());
        }
        let map = mapfile::load_map(&self.path, &self.options)?;
        tracing::info!(path = %self.path.display(), width = map.grid.width(), height = map.grid.height(), "local map read");
        self.loaded = Some(stamp);
        Ok(LocalUpdate {
            grid: Some(map.grid),
            pose: None,
        })
    }
}

/// The sending side of a [`ChannelSource`].
#[derive(Debug, Clone, Default)]
pub struct SourceHandle {
    pending: Arc<Mutex<LocalUpdate>>,
}

impl SourceHandle {
    fn lock(&self) -> std::sync::MutexGuard<'_, LocalUpdate> {
        self.pending
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Replaces the grid (only the latest unread one is kept).
    pub fn set_grid(&self, grid: OccupancyGrid) {
        self.lock().grid = Some(grid);
    }

    /// Replaces the pose.
    pub fn set_pose(&self, map_from_robot: Se2, covariance: [f64; 9]) {
        self.lock().pose = Some((map_from_robot, covariance));
    }
}

/// Grids and poses pushed from the same process.
#[derive(Debug, Default)]
pub struct ChannelSource {
    handle: SourceHandle,
}

impl ChannelSource {
    /// A source and the handle that feeds it.
    pub fn new() -> (Self, SourceHandle) {
        let handle = SourceHandle::default();
        (
            Self {
                handle: handle.clone(),
            },
            handle,
        )
    }
}

impl MapSource for ChannelSource {
    fn poll(&mut self, _now: Duration) -> Result<LocalUpdate, MapFileError> {
        Ok(std::mem::take(&mut *self.handle.lock()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapfile::{SaveOptions, save_map};
    use engine::geometry::se2;
    use engine::grid::{FREE, GridGeometry, OCCUPIED};

    fn grid(wall_col: u32) -> OccupancyGrid {
        let geometry = GridGeometry::new(20, 10, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut g = OccupancyGrid::filled(geometry, FREE);
        for row in 0..10 {
            g.set(wall_col, row, OCCUPIED);
        }
        g
    }

    #[test]
    fn file_source_rereads_only_changed_files_and_survives_a_bad_write() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.yaml");
        save_map(&grid(3), &path, &SaveOptions::default()).unwrap();
        let mut source = FileSource::new(&path, LoadOptions::default(), Duration::from_secs(1));
        let first = source.poll(Duration::ZERO).unwrap();
        assert_eq!(first.grid.unwrap().get(3, 0), Some(OCCUPIED));
        // Checked again only after the interval, and nothing changed.
        assert!(source.poll(Duration::from_secs(2)).unwrap().grid.is_none());
        // A half-written image is an error, and is read again once whole.
        let image = path.with_extension("pgm");
        std::fs::write(&image, b"P5\n20 10\n255\n").unwrap();
        assert!(source.poll(Duration::from_secs(4)).is_err());
        save_map(&grid(7), &path, &SaveOptions::default()).unwrap();
        let again = source.poll(Duration::from_secs(6)).unwrap();
        assert_eq!(again.grid.unwrap().get(7, 0), Some(OCCUPIED));
        // Every other kind of corrupt file is an error too (the runtime keeps the last good
        // grid), and a good write after them is read.
        let yaml = std::fs::read_to_string(&path).unwrap();
        let absurd = b"P5\n4000000000 4000000000\n255\n".to_vec();
        let cases: Vec<(&str, PathBuf, Vec<u8>)> = vec![
            ("an empty yaml", path.clone(), Vec::new()),
            ("a garbage yaml", path.clone(), vec![0xff, 0x00, b':', b'{']),
            (
                "a yaml cut short",
                path.clone(),
                yaml.as_bytes()[..yaml.len() / 2].to_vec(),
            ),
            ("an absurd image size", image.clone(), absurd),
            ("a garbage image", image.clone(), vec![0x42; 100]),
        ];
        let mut t = 8;
        for (what, file, bytes) in cases {
            save_map(&grid(7), &path, &SaveOptions::default()).unwrap();
            std::fs::write(&file, &bytes).unwrap();
            t += 2;
            let read = source.poll(Duration::from_secs(t));
            assert!(read.is_err(), "{what} was read: {read:?}");
        }
        save_map(&grid(9), &path, &SaveOptions::default()).unwrap();
        let last = source.poll(Duration::from_secs(t + 2)).unwrap();
        assert_eq!(last.grid.unwrap().get(9, 0), Some(OCCUPIED));
    }

    #[test]
    fn channel_source_hands_over_the_latest() {
        let (mut source, handle) = ChannelSource::new();
        assert!(source.poll(Duration::ZERO).unwrap().grid.is_none());
        handle.set_grid(grid(1));
        handle.set_grid(grid(2));
        handle.set_pose(se2(1.0, 2.0, 0.5), [0.0; 9]);
        let update = source.poll(Duration::ZERO).unwrap();
        assert_eq!(update.grid.unwrap().get(2, 0), Some(OCCUPIED));
        assert!(update.pose.is_some());
        assert!(source.poll(Duration::ZERO).unwrap().grid.is_none());
    }
}
