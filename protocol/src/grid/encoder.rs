//! The sender's side: turns successive snapshots into keyframes and deltas.

use std::collections::BTreeMap;

use super::{
    GridBody, GridGeometry, GridSnapshot, GridUpdate, MAX_ANCHOR_OFFSET, TileEncoding, TileEntry,
    TileIndex, UNKNOWN, extract, is_trinary, pack_codes, runs, trinary_code,
};
use crate::codec::{TILE_CELLS, TILE_SIZE};
use crate::error::InvalidBody;

/// One tile row of unknown cells.
const UNKNOWN_ROW: [i8; TILE_SIZE as usize] = [UNKNOWN; TILE_SIZE as usize];

/// How a [`GridEncoder`] paces keyframes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GridEncoderConfig {
    /// Send a keyframe after this many deltas, so a receiver that missed one recovers without
    /// asking (0: only when needed). The default, 200, is 10 s at 20 updates/s.
    pub keyframe_interval: u32,
}

impl Default for GridEncoderConfig {
    fn default() -> Self {
        Self {
            keyframe_interval: 200,
        }
    }
}

/// What was last sent: exactly what every up-to-date receiver holds.
#[derive(Debug, Clone)]
struct Sent {
    geometry: GridGeometry,
    revision: u64,
    /// Non-empty tiles as sent (cells outside the grid unknown).
    tiles: BTreeMap<TileIndex, Box<[i8]>>,
    deltas_since_keyframe: u32,
}

/// Sender side of the grid stream. Holds a copy of the tiles it last sent (about one byte per
/// cell of every known tile), so it diffs exactly and answers a snapshot query with the very
/// state its next delta builds on.
///
/// ```
/// use protocol::{GridAssembler, GridEncoder, GridEncoderConfig, GridSnapshot, Pose2};
///
/// let mut grid = GridSnapshot::unknown(300, 200, 0.05, Pose2::new(-5.0, -5.0, 0.0));
/// let mut encoder = GridEncoder::new(GridEncoderConfig::default());
/// let mut receiver = GridAssembler::new();
/// for step in 0..10u32 {
///     grid.revision += 1;
///     grid.cells[(step * 301) as usize] = 100;
///     if let Some(body) = encoder.next(&grid)? {
///         receiver.apply(&body)?;
///     }
/// }
/// assert_eq!(receiver.grid(), Some(&grid));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, Default)]
pub struct GridEncoder {
    config: GridEncoderConfig,
    sent: Option<Sent>,
    keyframe_requested: bool,
}

impl GridEncoder {
    /// An encoder that has sent nothing yet (its first body is a keyframe).
    pub fn new(config: GridEncoderConfig) -> Self {
        Self {
            config,
            sent: None,
            keyframe_requested: false,
        }
    }

    /// The revision of the last body produced, if any.
    pub fn revision(&self) -> Option<u64> {
        self.sent.as_ref().map(|sent| sent.revision)
    }

    /// Makes the next [`next`](Self::next) send a keyframe.
    pub fn request_keyframe(&mut self) {
        self.keyframe_requested = true;
    }

    /// The body to publish for `snapshot`: a keyframe when one is due or needed (first body,
    /// requested, interval reached, resolution or anchor changed), otherwise a delta against
    /// the last body produced. `None` when there is nothing to send (same revision, same
    /// geometry, same cells); the encoder's state is then unchanged.
    pub fn next(&mut self, snapshot: &GridSnapshot) -> Result<Option<GridBody>, InvalidBody> {
        snapshot.validate()?;
        let interval = self.config.keyframe_interval;
        let due = |sent: &Sent| interval > 0 && sent.deltas_since_keyframe >= interval;
        let geometry = match &self.sent {
            Some(sent) if !self.keyframe_requested && !due(sent) => {
                lattice_geometry(&sent.geometry, snapshot)
            }
            _ => None,
        };
        match geometry {
            Some(geometry) => Ok(self.delta(snapshot, geometry)),
            None => self.keyframe(snapshot).map(Some),
        }
    }

    /// A keyframe of `snapshot`, anchored at its origin; later deltas build on it.
    pub fn keyframe(&mut self, snapshot: &GridSnapshot) -> Result<GridBody, InvalidBody> {
        snapshot.validate()?;
        let geometry = GridGeometry {
            width: snapshot.width,
            height: snapshot.height,
            res_m_per_cell: snapshot.res_m_per_cell,
            origin: snapshot.origin,
            anchor: snapshot.origin,
            col_offset: 0,
            row_offset: 0,
        };
        let mut tiles = BTreeMap::new();
        for t in geometry.tiles() {
            let cells = extract(&geometry, &snapshot.cells, t);
            if cells.iter().any(|&v| v != UNKNOWN) {
                tiles.insert(t, cells);
            }
        }
        let sent = Sent {
            geometry,
            revision: snapshot.revision,
            tiles,
            deltas_since_keyframe: 0,
        };
        let body = keyframe_of(&sent);
        self.sent = Some(sent);
        self.keyframe_requested = false;
        Ok(body)
    }

    /// A keyframe of exactly what was last sent, for the snapshot queryable: a receiver that
    /// applies it can apply the next delta of the stream. `None` before the first body.
    pub fn current_keyframe(&self) -> Option<GridBody> {
        self.sent.as_ref().map(keyframe_of)
    }

    fn delta(&mut self, snapshot: &GridSnapshot, geometry: GridGeometry) -> Option<GridBody> {
        let sent = self.sent.as_mut()?;
        let window_moved = !sent.geometry.same_window(&geometry);
        let mut tiles = Vec::new();
        let mut tile_bytes = Vec::new();
        let mut cleared = Vec::new();
        let mut next_tiles = BTreeMap::new();
        for t in geometry.tiles() {
            if !window_moved {
                // Fast path: compare the grid's rows with what was sent, in place.
                let stored = sent.tiles.remove(&t);
                let same = runs(&geometry, t).all(|run| {
                    let now = snapshot.cells.get(run.grid..run.grid + run.len);
                    let then = match &stored {
                        Some(old) => old.get(run.tile..run.tile + run.len),
                        None => UNKNOWN_ROW.get(..run.len),
                    };
                    now.is_some() && now == then
                });
                match stored {
                    Some(old) if same => {
                        next_tiles.insert(t, old);
                        continue;
                    }
                    None if same => continue,
                    Some(old) => {
                        sent.tiles.insert(t, old);
                    }
                    None => {}
                }
            }
            let cells = extract(&geometry, &snapshot.cells, t);
            let known = cells.iter().any(|&v| v != UNKNOWN);
            // What the receiver holds for this tile once it has moved to the new window.
            let old = sent.tiles.remove(&t).map(|old| {
                if window_moved {
                    restrict(&geometry, t, &old)
                } else {
                    old
                }
            });
            let old_known = old
                .as_ref()
                .is_some_and(|old| old.iter().any(|&v| v != UNKNOWN));
            if known {
                let old_cells: &[i8] = old.as_deref().unwrap_or(&[UNKNOWN; TILE_CELLS]);
                if *old_cells != *cells {
                    let pairs = cells.iter().zip(old_cells.iter());
                    let encoding = if is_trinary(&cells) && is_trinary(old_cells) {
                        tile_bytes.extend(pack_codes(
                            pairs.map(|(&new, &old)| trinary_code(new) ^ trinary_code(old)),
                        ));
                        TileEncoding::Trinary
                    } else {
                        tile_bytes.extend(pairs.map(|(&new, &old)| (new ^ old) as u8));
                        TileEncoding::Bytes
                    };
                    tiles.push(TileEntry { index: t, encoding });
                }
                next_tiles.insert(t, cells);
            } else if old_known {
                cleared.push(t);
            }
        }
        let unchanged = tiles.is_empty()
            && cleared.is_empty()
            && snapshot.revision == sent.revision
            && geometry == sent.geometry;
        // Tiles left in `sent.tiles` are outside the new grid: receivers drop them too.
        sent.tiles = next_tiles;
        if unchanged {
            return None;
        }
        let body = GridBody {
            geometry,
            revision: snapshot.revision,
            update: GridUpdate::Delta {
                base_revision: sent.revision,
            },
            tiles,
            tile_bytes,
            cleared,
        };
        sent.geometry = geometry;
        sent.revision = snapshot.revision;
        sent.deltas_since_keyframe = sent.deltas_since_keyframe.saturating_add(1);
        Some(body)
    }
}

fn keyframe_of(sent: &Sent) -> GridBody {
    let mut tiles = Vec::with_capacity(sent.tiles.len());
    let mut tile_bytes = Vec::new();
    for (&index, cells) in &sent.tiles {
        let encoding = if is_trinary(cells) {
            tile_bytes.extend(pack_codes(cells.iter().map(|&v| trinary_code(v))));
            TileEncoding::Trinary
        } else {
            tile_bytes.extend(cells.iter().map(|&v| v as u8));
            TileEncoding::Bytes
        };
        tiles.push(TileEntry { index, encoding });
    }
    GridBody {
        geometry: sent.geometry,
        revision: sent.revision,
        update: GridUpdate::Keyframe,
        tiles,
        tile_bytes,
        cleared: Vec::new(),
    }
}

/// `tile` with the cells outside the grid of `geometry` set to unknown.
fn restrict(geometry: &GridGeometry, t: TileIndex, tile: &[i8]) -> Box<[i8]> {
    let mut out = vec![UNKNOWN; TILE_CELLS].into_boxed_slice();
    for run in runs(geometry, t) {
        let range = run.tile..run.tile + run.len;
        if let (Some(dst), Some(src)) = (out.get_mut(range.clone()), tile.get(range)) {
            dst.copy_from_slice(src);
        }
    }
    out
}

/// The geometry of `snapshot` on the lattice of `previous`, if its resolution and rotation are
/// the same and its origin sits a whole number of cells from the anchor.
fn lattice_geometry(previous: &GridGeometry, snapshot: &GridSnapshot) -> Option<GridGeometry> {
    /// Allowed distance from a whole cell, in cells (0.05 mm at 5 cm).
    const CELL_TOLERANCE: f64 = 1e-3;
    /// Allowed rotation difference, radians.
    const THETA_TOLERANCE: f64 = 1e-9;
    let anchor = previous.anchor;
    let res = previous.res_m_per_cell;
    if snapshot.res_m_per_cell.to_bits() != res.to_bits()
        || (snapshot.origin.theta - anchor.theta).abs() > THETA_TOLERANCE
    {
        return None;
    }
    let (sin, cos) = anchor.theta.sin_cos();
    let dx = snapshot.origin.x - anchor.x;
    let dy = snapshot.origin.y - anchor.y;
    let col = (cos * dx + sin * dy) / res;
    let row = (-sin * dx + cos * dy) / res;
    let whole = |value: f64| {
        let rounded = value.round();
        let fits = (value - rounded).abs() <= CELL_TOLERANCE
            && rounded.abs() <= f64::from(MAX_ANCHOR_OFFSET);
        // In range, so the cast is exact.
        fits.then_some(rounded as i32)
    };
    Some(GridGeometry {
        width: snapshot.width,
        height: snapshot.height,
        res_m_per_cell: res,
        origin: snapshot.origin,
        anchor,
        col_offset: whole(col)?,
        row_offset: whole(row)?,
    })
}
