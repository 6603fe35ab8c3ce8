//! Conversions between the engine's core types and the wire types, in one place.

use engine::features::{FeatureSet, Keypoint};
use engine::geometry::{Se2, se2, xytheta};
use engine::grid::{GridError, GridGeometry, OccupancyGrid};
use protocol::{Feature, FeaturesBody, GridSnapshot, Pose2};

/// A transform on the wire.
pub fn pose2_of(t: &Se2) -> Pose2 {
    let (x, y, theta) = xytheta(t);
    Pose2::new(x, y, theta)
}

/// A transform from the wire (validated by the protocol: finite).
pub fn se2_of(p: &Pose2) -> Se2 {
    se2(p.x, p.y, p.theta)
}

/// A grid for the wire, at `revision`.
pub fn snapshot_of(grid: &OccupancyGrid, revision: u64) -> GridSnapshot {
    let g = grid.geometry();
    GridSnapshot {
        width: g.width(),
        height: g.height(),
        res_m_per_cell: g.res_m_per_cell(),
        origin: pose2_of(&g.map_from_grid()),
        revision,
        cells: grid.cells().to_vec(),
    }
}

/// A grid from the wire.
pub fn grid_of(snapshot: &GridSnapshot) -> Result<OccupancyGrid, GridError> {
    let geometry = GridGeometry::new(
        snapshot.width,
        snapshot.height,
        snapshot.res_m_per_cell,
        se2_of(&snapshot.origin),
    )?;
    OccupancyGrid::new(geometry, snapshot.cells.clone())
}

/// Features for the wire, tagged with the grid revision they were computed on.
pub fn features_body_of(features: &FeatureSet, grid_revision: u64) -> FeaturesBody {
    FeaturesBody {
        grid_revision,
        features: features
            .keypoints
            .iter()
            .zip(&features.descriptors)
            .map(|(k, d)| Feature {
                keypoint: protocol::Keypoint {
                    x_cells: k.x_cells,
                    y_cells: k.y_cells,
                    angle_deg: k.angle_deg,
                    size_cells: k.size_cells,
                    response: k.response,
                    octave: k.octave,
                },
                descriptor: *d,
            })
            .collect(),
    }
}

/// Features from the wire.
pub fn feature_set_of(body: &FeaturesBody) -> FeatureSet {
    let (keypoints, descriptors) = body
        .features
        .iter()
        .map(|f| {
            let k = &f.keypoint;
            (
                Keypoint {
                    x_cells: k.x_cells,
                    y_cells: k.y_cells,
                    angle_deg: k.angle_deg,
                    size_cells: k.size_cells,
                    response: k.response,
                    octave: k.octave,
                },
                f.descriptor,
            )
        })
        .unzip();
    FeatureSet {
        keypoints,
        descriptors,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use engine::grid::{FREE, OCCUPIED};

    #[test]
    fn grid_round_trips_through_the_wire_type() {
        let geometry = GridGeometry::new(7, 5, 0.05, se2(1.5, -2.0, 0.3)).unwrap();
        let mut grid = OccupancyGrid::filled(geometry, FREE);
        grid.set(3, 2, OCCUPIED);
        let snapshot = snapshot_of(&grid, 9);
        assert_eq!(snapshot.revision, 9);
        snapshot.validate().unwrap();
        let back = grid_of(&snapshot).unwrap();
        assert_eq!(back.cells(), grid.cells());
        let (x, y, th) = xytheta(&back.geometry().map_from_grid());
        assert!((x - 1.5).abs() < 1e-12 && (y + 2.0).abs() < 1e-12 && (th - 0.3).abs() < 1e-12);
    }

    #[test]
    fn features_round_trip() {
        let set = FeatureSet {
            keypoints: vec![Keypoint {
                x_cells: 1.5,
                y_cells: 2.5,
                angle_deg: 30.0,
                size_cells: 31.0,
                response: 0.01,
                octave: 2,
            }],
            descriptors: vec![[7; 32]],
        };
        let body = features_body_of(&set, 4);
        body.validate().unwrap();
        assert_eq!(body.grid_revision, 4);
        assert_eq!(feature_set_of(&body), set);
    }
}
