//! The receiver's side: rebuilds a peer's grid from keyframes and deltas.

use super::{
    GridBody, GridGeometry, GridSnapshot, GridUpdate, TileEncoding, TileEntry, TileIndex, UNKNOWN,
    extract, is_trinary, runs, trinary_code, trinary_value, unpack_codes, unpack_values,
    valid_cell,
};
use crate::codec::TILE_CELLS;
use crate::error::{ApplyError, InvalidBody, NeedKeyframe};

/// What [`GridAssembler::apply`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Applied {
    /// The revision now held.
    pub revision: u64,
    /// Whether the body was a keyframe.
    pub keyframe: bool,
    /// Tiles written.
    pub tiles_written: usize,
    /// Tiles cleared to unknown.
    pub tiles_cleared: usize,
}

#[derive(Debug, Clone)]
struct Held {
    geometry: GridGeometry,
    grid: GridSnapshot,
}

/// Receiver side of one peer's grid stream: holds the reconstructed grid.
#[derive(Debug, Clone, Default)]
pub struct GridAssembler {
    held: Option<Held>,
}

impl GridAssembler {
    /// An assembler holding nothing (it needs a keyframe first).
    pub fn new() -> Self {
        Self::default()
    }

    /// The grid held, as the sender had it at [`revision`](Self::revision).
    pub fn grid(&self) -> Option<&GridSnapshot> {
        self.held.as_ref().map(|held| &held.grid)
    }

    /// The geometry of the grid held, with its tile anchor.
    pub fn geometry(&self) -> Option<&GridGeometry> {
        self.held.as_ref().map(|held| &held.geometry)
    }

    /// The revision held.
    pub fn revision(&self) -> Option<u64> {
        self.held.as_ref().map(|held| held.grid.revision)
    }

    /// Forgets the grid (for example when the peer announces a new map epoch).
    pub fn reset(&mut self) {
        self.held = None;
    }

    /// Applies a keyframe (always) or a delta (if it builds on the revision held). On error
    /// nothing changes; on [`ApplyError::NeedKeyframe`] ask the sender for its snapshot.
    pub fn apply(&mut self, body: &GridBody) -> Result<Applied, ApplyError> {
        body.validate()?;
        match body.update {
            GridUpdate::Keyframe => self.apply_keyframe(body),
            GridUpdate::Delta { base_revision } => self.apply_delta(body, base_revision),
        }
    }

    fn apply_keyframe(&mut self, body: &GridBody) -> Result<Applied, ApplyError> {
        let geometry = body.geometry;
        let mut resolved = Vec::with_capacity(body.tiles.len());
        for (entry, bytes) in body.tile_data() {
            resolved.push((entry.index, resolve(entry, bytes, None)?));
        }
        let mut cells = vec![UNKNOWN; geometry.cell_count()];
        write_tiles(&geometry, &mut cells, &resolved);
        self.held = Some(Held {
            geometry,
            grid: snapshot_of(&geometry, body.revision, cells),
        });
        Ok(Applied {
            revision: body.revision,
            keyframe: true,
            tiles_written: body.tiles.len(),
            tiles_cleared: 0,
        })
    }

    fn apply_delta(&mut self, body: &GridBody, base_revision: u64) -> Result<Applied, ApplyError> {
        let Some(held) = self.held.as_mut() else {
            return Err(ApplyError::NeedKeyframe(NeedKeyframe::NoBase));
        };
        if held.grid.revision != base_revision {
            return Err(ApplyError::NeedKeyframe(NeedKeyframe::BaseMismatch {
                have: held.grid.revision,
                base: base_revision,
            }));
        }
        let geometry = body.geometry;
        if !held.geometry.same_lattice(&geometry) {
            return Err(ApplyError::NeedKeyframe(NeedKeyframe::GeometryChanged));
        }
        let relaid = (!held.geometry.same_window(&geometry))
            .then(|| relayout(&held.geometry, &held.grid.cells, &geometry));
        let base = relaid.as_deref().unwrap_or(&held.grid.cells);

        // Resolve (and so check) every tile before touching the grid.
        let mut resolved = Vec::with_capacity(body.tiles.len());
        for (entry, bytes) in body.tile_data() {
            let old = extract(&geometry, base, entry.index);
            resolved.push((entry.index, resolve(entry, bytes, Some(&old))?));
        }

        let mut cells = relaid.unwrap_or_else(|| std::mem::take(&mut held.grid.cells));
        write_tiles(&geometry, &mut cells, &resolved);
        for &t in &body.cleared {
            for run in runs(&geometry, t) {
                if let Some(dst) = cells.get_mut(run.grid..run.grid + run.len) {
                    dst.fill(UNKNOWN);
                }
            }
        }
        held.geometry = geometry;
        held.grid = snapshot_of(&geometry, body.revision, cells);
        Ok(Applied {
            revision: body.revision,
            keyframe: false,
            tiles_written: body.tiles.len(),
            tiles_cleared: body.cleared.len(),
        })
    }
}

/// The cell values of one carried tile: from its bytes alone in a keyframe (`old` is `None`),
/// from its bytes and the tile held in a delta.
fn resolve(entry: TileEntry, bytes: &[u8], old: Option<&[i8]>) -> Result<Box<[i8]>, InvalidBody> {
    let mut out = vec![UNKNOWN; TILE_CELLS].into_boxed_slice();
    match (entry.encoding, old) {
        (TileEncoding::Bytes, None) => {
            for (o, &b) in out.iter_mut().zip(bytes) {
                *o = b as i8;
            }
        }
        (TileEncoding::Bytes, Some(old)) => {
            for ((o, &b), &prev) in out.iter_mut().zip(bytes).zip(old) {
                *o = prev ^ b as i8;
            }
        }
        (TileEncoding::Trinary, None) => unpack_values(bytes, &mut out),
        (TileEncoding::Trinary, old) => {
            if old.is_some_and(|old| !is_trinary(old)) {
                return Err(InvalidBody::NotTrinary);
            }
            let codes = unpack_codes(bytes);
            let old = old.unwrap_or(&[UNKNOWN; TILE_CELLS]);
            for ((o, &code), &prev) in out.iter_mut().zip(codes.iter()).zip(old) {
                *o = trinary_value(code ^ trinary_code(prev)).ok_or(InvalidBody::TrinaryCode)?;
            }
        }
    }
    let bad = out.iter().fold(false, |bad, &v| bad | !valid_cell(v));
    if bad {
        let value = out
            .iter()
            .copied()
            .find(|v| !valid_cell(*v))
            .unwrap_or(UNKNOWN);
        return Err(InvalidBody::CellValue { value });
    }
    Ok(out)
}

/// Writes the part of each tile inside the grid.
fn write_tiles(geometry: &GridGeometry, cells: &mut [i8], tiles: &[(TileIndex, Box<[i8]>)]) {
    for (t, values) in tiles {
        for run in runs(geometry, *t) {
            if let (Some(dst), Some(src)) = (
                cells.get_mut(run.grid..run.grid + run.len),
                values.get(run.tile..run.tile + run.len),
            ) {
                dst.copy_from_slice(src);
            }
        }
    }
}

fn snapshot_of(geometry: &GridGeometry, revision: u64, cells: Vec<i8>) -> GridSnapshot {
    GridSnapshot {
        width: geometry.width,
        height: geometry.height,
        res_m_per_cell: geometry.res_m_per_cell,
        origin: geometry.origin,
        revision,
        cells,
    }
}

/// `cells` of the grid `old` moved into the window of `new` (same lattice): cells in both keep
/// their value, new ones are unknown.
fn relayout(old: &GridGeometry, cells: &[i8], new: &GridGeometry) -> Vec<i8> {
    let mut out = vec![UNKNOWN; new.cell_count()];
    let (old_c0, old_r0) = (i64::from(old.col_offset), i64::from(old.row_offset));
    let (new_c0, new_r0) = (i64::from(new.col_offset), i64::from(new.row_offset));
    let first_col = old_c0.max(new_c0);
    let end_col = (old_c0 + i64::from(old.width)).min(new_c0 + i64::from(new.width));
    if end_col <= first_col {
        return out;
    }
    let first_row = old_r0.max(new_r0);
    let end_row = (old_r0 + i64::from(old.height)).min(new_r0 + i64::from(new.height));
    let index = |row: i64, col: i64, c0: i64, r0: i64, width: u32| {
        usize::try_from((row - r0) * i64::from(width) + (col - c0)).ok()
    };
    let len = (end_col - first_col) as usize;
    for row in first_row..end_row {
        let (Some(src), Some(dst)) = (
            index(row, first_col, old_c0, old_r0, old.width),
            index(row, first_col, new_c0, new_r0, new.width),
        ) else {
            continue;
        };
        if let (Some(src), Some(dst)) = (cells.get(src..src + len), out.get_mut(dst..dst + len)) {
            dst.copy_from_slice(src);
        }
    }
    out
}
