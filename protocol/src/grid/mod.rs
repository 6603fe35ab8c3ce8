//! Tiled grids: the grid body, its geometry, and the plain snapshot both ends convert to.
//!
//! # Tiles and the anchor
//! Tiles are [`TILE_SIZE`]² cells anchored to the map frame, not to the grid: the geometry
//! carries an *anchor* pose (the corner of anchor cell (0, 0)) and the grid's integer cell
//! offset from it, so tile `(tx, ty)` covers anchor cells `[64·tx, 64·tx + 64) x [64·ty, 64·ty +
//! 64)` whatever the grid's current size. A SLAM map that grows (its origin moving by whole
//! cells) keeps its tiles and still travels as deltas. A change of resolution or of the
//! anchor (an origin moved by a fraction of a cell, or rotated) needs a keyframe; the
//! [`GridEncoder`] sends one by itself.
//!
//! Every tile on the wire holds all [`TILE_CELLS`] cells; the encoder sends cells outside the
//! grid as unknown in a keyframe, and receivers ignore them.
//!
//! # Keyframes and deltas
//! A keyframe lists every tile with at least one known cell, as cell values. A delta against
//! `base_revision` lists the tiles whose cells changed since then, each as the XOR of its new
//! and its old cell bytes (a tile the receiver does not hold counts as all unknown), and the
//! tiles that went back to all unknown in `cleared`. XOR leaves zeros wherever nothing
//! changed, which the compressor all but removes. A receiver whose revision is not
//! `base_revision` gets [`NeedKeyframe`](crate::NeedKeyframe) and asks for a snapshot.

mod assembler;
mod encoder;

pub use assembler::{Applied, GridAssembler};
pub use encoder::{GridEncoder, GridEncoderConfig};

use serde::{Deserialize, Serialize};

use crate::codec::{
    MAX_GRID_CELLS, MAX_GRID_SIDE, MAX_TILES, TILE_CELLS, TILE_SIZE, blob, bounded_vec,
};
use crate::error::InvalidBody;
use crate::pose::{Pose2, at_most, positive};

/// Cell value of an unknown cell.
pub const UNKNOWN: i8 = -1;
/// Highest occupancy value (certainly occupied).
pub const MAX_OCCUPANCY: i8 = 100;
/// Largest distance, in cells per axis, between a grid and its tile anchor.
pub const MAX_ANCHOR_OFFSET: i32 = 1 << 24;
/// Most bytes of tile data in one body.
pub const MAX_TILE_BYTES: usize = MAX_TILES * TILE_CELLS;

const TILE: i64 = TILE_SIZE as i64;

/// A tile's position on the anchor's tile lattice (row first, so tiles sort row-major).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct TileIndex {
    /// Tile row: anchor rows `64·ty .. 64·ty + 64`.
    pub ty: i32,
    /// Tile column: anchor columns `64·tx .. 64·tx + 64`.
    pub tx: i32,
}

/// Where a grid lies: its size, resolution, ROS origin, and its place on the tile anchor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridGeometry {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Metres per cell: finite and positive.
    pub res_m_per_cell: f64,
    /// `map_from_grid`: the map-frame pose of the corner of cell (0, 0) (ROS
    /// `OccupancyGrid.info.origin`).
    pub origin: Pose2,
    /// `map_from_anchor`: the map-frame pose of the corner of anchor cell (0, 0), which fixes
    /// the tile lattice.
    pub anchor: Pose2,
    /// Anchor column of grid column 0.
    pub col_offset: i32,
    /// Anchor row of grid row 0.
    pub row_offset: i32,
}

impl GridGeometry {
    /// Checks the protocol's rules: size within [`MAX_GRID_SIDE`] and [`MAX_GRID_CELLS`],
    /// resolution finite and positive, finite poses, offsets within [`MAX_ANCHOR_OFFSET`].
    pub fn validate(&self) -> Result<(), InvalidBody> {
        check_size(self.width, self.height)?;
        positive("grid resolution", self.res_m_per_cell)?;
        self.origin.validate("grid origin")?;
        self.anchor.validate("grid anchor")?;
        if self.col_offset.unsigned_abs() > MAX_ANCHOR_OFFSET.unsigned_abs()
            || self.row_offset.unsigned_abs() > MAX_ANCHOR_OFFSET.unsigned_abs()
        {
            return Err(InvalidBody::GridOffset {
                col: self.col_offset,
                row: self.row_offset,
            });
        }
        Ok(())
    }

    /// Number of cells (`width · height`).
    pub fn cell_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Inclusive tile ranges `(ty, tx)` that the grid overlaps.
    fn tile_span(&self) -> ((i64, i64), (i64, i64)) {
        let span = |offset: i32, len: u32| {
            let first = i64::from(offset);
            let last = first + i64::from(len) - 1;
            (first.div_euclid(TILE), last.div_euclid(TILE))
        };
        (
            span(self.row_offset, self.height),
            span(self.col_offset, self.width),
        )
    }

    /// Every tile the grid overlaps, row-major.
    pub fn tiles(&self) -> impl Iterator<Item = TileIndex> + use<> {
        let ((ty0, ty1), (tx0, tx1)) = self.tile_span();
        (ty0..=ty1).flat_map(move |ty| {
            (tx0..=tx1).filter_map(move |tx| {
                Some(TileIndex {
                    ty: i32::try_from(ty).ok()?,
                    tx: i32::try_from(tx).ok()?,
                })
            })
        })
    }

    /// Whether tile `t` overlaps the grid.
    pub fn overlaps(&self, t: TileIndex) -> bool {
        let ((ty0, ty1), (tx0, tx1)) = self.tile_span();
        (ty0..=ty1).contains(&i64::from(t.ty)) && (tx0..=tx1).contains(&i64::from(t.tx))
    }

    /// Same resolution and anchor (bit for bit): tiles of one mean the same cells in the other.
    pub fn same_lattice(&self, other: &GridGeometry) -> bool {
        self.res_m_per_cell.to_bits() == other.res_m_per_cell.to_bits()
            && self.anchor.x.to_bits() == other.anchor.x.to_bits()
            && self.anchor.y.to_bits() == other.anchor.y.to_bits()
            && self.anchor.theta.to_bits() == other.anchor.theta.to_bits()
    }

    /// Same cells of the lattice (size and offset).
    pub fn same_window(&self, other: &GridGeometry) -> bool {
        (self.width, self.height, self.col_offset, self.row_offset)
            == (
                other.width,
                other.height,
                other.col_offset,
                other.row_offset,
            )
    }
}

fn check_size(width: u32, height: u32) -> Result<(), InvalidBody> {
    let cells = u64::from(width) * u64::from(height);
    if width == 0
        || height == 0
        || width > MAX_GRID_SIDE
        || height > MAX_GRID_SIDE
        || cells > MAX_GRID_CELLS
    {
        return Err(InvalidBody::GridSize { width, height });
    }
    Ok(())
}

/// One row of a tile that lies inside the grid: `len` cells at `tile` in the tile and at
/// `grid` in the grid's row-major cells.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Run {
    pub(crate) tile: usize,
    pub(crate) grid: usize,
    pub(crate) len: usize,
}

/// The rows of tile `t` inside the grid of `geometry` (validated, so nothing overflows).
pub(crate) fn runs(geometry: &GridGeometry, t: TileIndex) -> impl Iterator<Item = Run> + use<> {
    let width = i64::from(geometry.width);
    let height = i64::from(geometry.height);
    let col0 = i64::from(geometry.col_offset);
    let row0 = i64::from(geometry.row_offset);
    let tile_col0 = i64::from(t.tx) * TILE;
    let tile_row0 = i64::from(t.ty) * TILE;
    let first_col = tile_col0.max(col0);
    let end_col = (tile_col0 + TILE).min(col0 + width);
    (0..TILE).filter_map(move |local_row| {
        let grid_row = tile_row0 + local_row - row0;
        if end_col <= first_col || !(0..height).contains(&grid_row) {
            return None;
        }
        Some(Run {
            tile: usize::try_from(local_row * TILE + first_col - tile_col0).ok()?,
            grid: usize::try_from(grid_row * width + first_col - col0).ok()?,
            len: usize::try_from(end_col - first_col).ok()?,
        })
    })
}

/// Whether a grid body is a keyframe or a delta.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum GridUpdate {
    /// Every known tile; replaces whatever the receiver holds.
    Keyframe,
    /// Only tiles changed since `base_revision`.
    Delta {
        /// The revision the receiver must hold to apply this delta.
        base_revision: u64,
    },
}

/// How one tile's cells are written in [`GridBody::tile_bytes`]. Cells are row-major within
/// the tile, row 0 lowest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum TileEncoding {
    /// One byte per cell ([`TILE_CELLS`] bytes): the cell value (`i8` as `u8`) in a keyframe,
    /// its XOR with the receiver's cell value in a delta.
    Bytes,
    /// Two bits per cell, four cells per byte, lowest bits first ([`TILE_CELLS`] / 4 bytes),
    /// for tiles holding only -1, 0 and 100 (trinary maps, as most SLAM systems publish):
    /// codes 0 unknown, 1 free (0), 2 occupied (100); 3 is invalid. In a delta, the XOR of the
    /// new and the old codes (both tiles trinary).
    Trinary,
}

impl TileEncoding {
    /// Bytes of one tile in this encoding.
    pub const fn byte_len(self) -> usize {
        match self {
            TileEncoding::Bytes => TILE_CELLS,
            TileEncoding::Trinary => TILE_CELLS / 4,
        }
    }
}

/// A tile carried by a grid body, and how its bytes are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TileEntry {
    /// Which tile.
    pub index: TileIndex,
    /// How its bytes are written.
    pub encoding: TileEncoding,
}

/// A grid keyframe or delta (see the [module docs](self)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridBody {
    /// Size, resolution, origin and tile anchor of the grid after this body.
    pub geometry: GridGeometry,
    /// The sender's grid revision after this body.
    pub revision: u64,
    /// Keyframe or delta.
    pub update: GridUpdate,
    /// Tiles carried, strictly increasing (row-major), each overlapping the grid.
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_TILES>")]
    pub tiles: Vec<TileEntry>,
    /// The tiles' bytes, one after the other, each as long as its encoding says.
    #[serde(
        serialize_with = "blob::serialize",
        deserialize_with = "blob::deserialize::<_, MAX_TILE_BYTES>"
    )]
    pub tile_bytes: Vec<u8>,
    /// Tiles that went back to all unknown (deltas only), strictly increasing.
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_TILES>")]
    pub cleared: Vec<TileIndex>,
}

impl GridBody {
    /// Whether this is a keyframe.
    pub fn is_keyframe(&self) -> bool {
        self.update == GridUpdate::Keyframe
    }

    /// Each carried tile with its bytes (stops early if `tile_bytes` is too short; see
    /// [`validate`](Self::validate)).
    pub fn tile_data(&self) -> impl Iterator<Item = (TileEntry, &[u8])> {
        let mut rest = self.tile_bytes.as_slice();
        self.tiles.iter().map_while(move |entry| {
            let (bytes, tail) = rest.split_at_checked(entry.encoding.byte_len())?;
            rest = tail;
            Some((*entry, bytes))
        })
    }

    /// Checks the protocol's rules: geometry, tile counts and order, tiles overlapping the
    /// grid, tile bytes as long as the encodings say, no tile both sent and cleared, keyframes
    /// clear nothing and hold only valid cells.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        self.geometry.validate()?;
        for len in [self.tiles.len(), self.cleared.len()] {
            at_most("tiles", len, MAX_TILES)?;
        }
        check_tile_list(&self.geometry, self.tiles.iter().map(|entry| entry.index))?;
        check_tile_list(&self.geometry, self.cleared.iter().copied())?;
        let expected: u64 = self
            .tiles
            .iter()
            .map(|entry| entry.encoding.byte_len() as u64)
            .sum();
        if self.tile_bytes.len() as u64 != expected {
            return Err(InvalidBody::TileBytes {
                expected,
                got: self.tile_bytes.len() as u64,
            });
        }
        let mut sent = self.tiles.iter().map(|entry| entry.index).peekable();
        let mut cleared = self.cleared.iter().copied().peekable();
        while let (Some(a), Some(b)) = (sent.peek(), cleared.peek()) {
            match a.cmp(b) {
                std::cmp::Ordering::Less => {
                    sent.next();
                }
                std::cmp::Ordering::Greater => {
                    cleared.next();
                }
                std::cmp::Ordering::Equal => {
                    return Err(InvalidBody::DuplicateTile { tx: a.tx, ty: a.ty });
                }
            }
        }
        if self.is_keyframe() {
            if !self.cleared.is_empty() {
                return Err(InvalidBody::ClearedInKeyframe);
            }
            for (entry, bytes) in self.tile_data() {
                match entry.encoding {
                    TileEncoding::Bytes => check_cell_bytes(bytes)?,
                    TileEncoding::Trinary => check_trinary_codes(bytes)?,
                }
            }
        }
        Ok(())
    }
}

/// Strictly increasing and every tile overlapping the grid.
fn check_tile_list(
    geometry: &GridGeometry,
    tiles: impl Iterator<Item = TileIndex>,
) -> Result<(), InvalidBody> {
    let mut previous: Option<TileIndex> = None;
    for t in tiles {
        if previous.is_some_and(|p| p >= t) {
            return Err(InvalidBody::DuplicateTile { tx: t.tx, ty: t.ty });
        }
        if !geometry.overlaps(t) {
            return Err(InvalidBody::TileOutsideGrid { tx: t.tx, ty: t.ty });
        }
        previous = Some(t);
    }
    Ok(())
}

/// Trinary code of a cell value (3 for values that have none).
pub(crate) const fn trinary_code(value: i8) -> u8 {
    match value {
        UNKNOWN => 0,
        0 => 1,
        MAX_OCCUPANCY => 2,
        _ => 3,
    }
}

/// Cell value of a trinary code (`None` for 3).
pub(crate) const fn trinary_value(code: u8) -> Option<i8> {
    match code & 3 {
        0 => Some(UNKNOWN),
        1 => Some(0),
        2 => Some(MAX_OCCUPANCY),
        _ => None,
    }
}

/// Cell values of the four codes in each byte; code 3 gives 101, which no check lets through.
const UNPACK_VALUES: [[i8; 4]; 256] = {
    let mut table = [[0i8; 4]; 256];
    let mut byte = 0;
    while byte < 256 {
        let mut k = 0;
        while k < 4 {
            table[byte][k] = match (byte >> (2 * k)) & 3 {
                0 => UNKNOWN,
                1 => 0,
                2 => MAX_OCCUPANCY,
                _ => MAX_OCCUPANCY + 1,
            };
            k += 1;
        }
        byte += 1;
    }
    table
};

/// Unpacks [`TILE_CELLS`] two-bit codes.
pub(crate) fn unpack_codes(packed: &[u8]) -> Box<[u8]> {
    let mut codes = vec![0u8; TILE_CELLS].into_boxed_slice();
    for (quad, &byte) in codes.chunks_exact_mut(4).zip(packed) {
        for (shift, code) in quad.iter_mut().enumerate() {
            *code = (byte >> (2 * shift)) & 3;
        }
    }
    codes
}

/// Unpacks [`TILE_CELLS`] two-bit codes straight to cell values (code 3 to the invalid 101).
pub(crate) fn unpack_values(packed: &[u8], out: &mut [i8]) {
    for (quad, &byte) in out.chunks_exact_mut(4).zip(packed) {
        quad.copy_from_slice(&UNPACK_VALUES[usize::from(byte)]);
    }
}

/// Packs codes (0..=3) four to a byte.
pub(crate) fn pack_codes(codes: impl Iterator<Item = u8>) -> Vec<u8> {
    let mut packed = vec![0u8; TILE_CELLS / 4];
    for (i, code) in codes.enumerate().take(TILE_CELLS) {
        if let Some(byte) = packed.get_mut(i / 4) {
            *byte |= (code & 3) << (2 * (i % 4));
        }
    }
    packed
}

fn check_trinary_codes(packed: &[u8]) -> Result<(), InvalidBody> {
    // A code 3 has both bits of its pair set.
    let bad = packed
        .iter()
        .fold(false, |bad, &b| bad | ((b & (b >> 1) & 0x55) != 0));
    if bad {
        Err(InvalidBody::TrinaryCode)
    } else {
        Ok(())
    }
}

/// Tile `t` of a grid's cells, unknown outside the grid.
pub(crate) fn extract(geometry: &GridGeometry, cells: &[i8], t: TileIndex) -> Box<[i8]> {
    let mut tile = vec![UNKNOWN; TILE_CELLS].into_boxed_slice();
    for run in runs(geometry, t) {
        if let (Some(dst), Some(src)) = (
            tile.get_mut(run.tile..run.tile + run.len),
            cells.get(run.grid..run.grid + run.len),
        ) {
            dst.copy_from_slice(src);
        }
    }
    tile
}

/// Whether every value of a tile has a trinary code.
pub(crate) fn is_trinary(tile: &[i8]) -> bool {
    !tile
        .iter()
        .fold(false, |bad, &v| bad | (trinary_code(v) == 3))
}

/// Whether a cell value is allowed (-1..=100).
pub fn valid_cell(value: i8) -> bool {
    (UNKNOWN..=MAX_OCCUPANCY).contains(&value)
}

/// Checks that every byte is a cell value in -1..=100 (branch-free scan, then find the culprit).
pub(crate) fn check_cell_bytes(bytes: &[u8]) -> Result<(), InvalidBody> {
    // -1 (0xFF) wraps to 0 and 0..=100 to 1..=101; anything else lands above 101.
    let bad = bytes
        .iter()
        .fold(false, |bad, &b| bad | (b.wrapping_add(1) > 101));
    match bad.then(|| bytes.iter().find(|b| b.wrapping_add(1) > 101)) {
        Some(Some(&b)) => Err(InvalidBody::CellValue {
            value: i8::from_ne_bytes([b]),
        }),
        _ => Ok(()),
    }
}

/// A grid as plain data, as both ends see it: ROS `OccupancyGrid` values (-1 unknown,
/// 0..=100), row-major, row 0 at the lowest y. The agent converts its own grid type to and from
/// this.
#[derive(Debug, Clone, PartialEq)]
pub struct GridSnapshot {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Metres per cell.
    pub res_m_per_cell: f64,
    /// `map_from_grid`: the map-frame pose of the corner of cell (0, 0).
    pub origin: Pose2,
    /// The sender's grid revision (grows with every change).
    pub revision: u64,
    /// `width · height` cells.
    pub cells: Vec<i8>,
}

impl GridSnapshot {
    /// An all-unknown grid.
    pub fn unknown(width: u32, height: u32, res_m_per_cell: f64, origin: Pose2) -> Self {
        Self {
            width,
            height,
            res_m_per_cell,
            origin,
            revision: 0,
            cells: vec![UNKNOWN; width as usize * height as usize],
        }
    }

    /// The cell at column `col`, row `row`, if inside.
    pub fn get(&self, col: u32, row: u32) -> Option<i8> {
        if col >= self.width || row >= self.height {
            return None;
        }
        self.cells
            .get(row as usize * self.width as usize + col as usize)
            .copied()
    }

    /// Checks that the snapshot can be sent: size within the limits, as many cells as
    /// `width · height`, values in -1..=100, finite origin, positive finite resolution.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        check_size(self.width, self.height)?;
        let expected = u64::from(self.width) * u64::from(self.height);
        if self.cells.len() as u64 != expected {
            return Err(InvalidBody::CellCount {
                expected,
                got: self.cells.len() as u64,
            });
        }
        positive("grid resolution", self.res_m_per_cell)?;
        self.origin.validate("grid origin")?;
        let bad = self
            .cells
            .iter()
            .fold(false, |bad, &v| bad | !valid_cell(v));
        match bad.then(|| self.cells.iter().find(|v| !valid_cell(**v))) {
            Some(Some(&value)) => Err(InvalidBody::CellValue { value }),
            _ => Ok(()),
        }
    }
}
