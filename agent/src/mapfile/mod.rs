//! ROS map_server map files: a YAML plus a PGM (P5 or P2) or PNG image.
//!
//! Reading honours every YAML field (`image` relative to the YAML, `resolution`, `origin` with
//! yaw, `negate`, `occupied_thresh`, `free_thresh`, `mode`); a bare image takes resolution and
//! origin from [`LoadOptions::bare`]. Writing produces what map_saver would: trinary
//! 0 / 254 / 205, or scale. Every failure names the file and the problem.

mod pixels;
mod yaml;

pub use pixels::{Interpretation, MapMode};
pub use yaml::{MapYaml, YamlError};

use crate::fsutil::atomic_write;
use engine::geometry::se2;
use engine::grid::{GridError, GridGeometry, OccupancyGrid, Palette, UNKNOWN};
use image::{DynamicImage, ImageEncoder, ImageReader, Limits};
use std::io::Cursor;
use std::path::{Path, PathBuf};

/// Largest width or height accepted by default, in cells.
pub const DEFAULT_MAX_SIDE_CELLS: u32 = 20_000;

/// A map file could not be read or written.
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct MapFileError {
    /// The file at fault.
    pub path: PathBuf,
    /// What went wrong with it.
    pub kind: MapFileErrorKind,
}

/// What went wrong with a map file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MapFileErrorKind {
    /// The file could not be opened, read or written.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The YAML is malformed or has a bad value.
    #[error("{0}")]
    Yaml(#[from] YamlError),
    /// The image is corrupt, truncated or of a format we do not read.
    #[error("bad image: {0}")]
    Image(String),
    /// The image is larger than the configured limit.
    #[error("{width}x{height} pixels is larger than the limit of {max}x{max}")]
    TooLarge {
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
        /// The limit on each side.
        max: u32,
    },
    /// A bare image was given without a resolution to place it.
    #[error("a bare image needs a resolution (and an origin): use a map YAML or pass them")]
    NeedsResolution,
    /// The file name has an extension we do not know.
    #[error("unsupported file type (expected .yaml, .pgm or .png)")]
    UnsupportedExtension,
    /// The values do not make a valid grid.
    #[error("{0}")]
    Grid(#[from] GridError),
}

fn fail(path: &Path, kind: impl Into<MapFileErrorKind>) -> MapFileError {
    MapFileError {
        path: path.to_owned(),
        kind: kind.into(),
    }
}

/// Placement for an image read without a YAML.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BarePlacement {
    /// Metres per cell.
    pub resolution: f64,
    /// x, y (metres) and yaw (radians) of the lower-left corner.
    pub origin: [f64; 3],
}

/// How to read a map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoadOptions {
    /// Images wider or taller than this are refused before decoding.
    pub max_side_cells: u32,
    /// Resolution and origin for a bare `.pgm`/`.png`; ignored for a YAML.
    pub bare: Option<BarePlacement>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            max_side_cells: DEFAULT_MAX_SIDE_CELLS,
            bare: None,
        }
    }
}

/// A map read from disk.
#[derive(Clone, Debug)]
pub struct LoadedMap {
    /// The grid, in the map's own frame.
    pub grid: OccupancyGrid,
    /// The image file the cells came from.
    pub image_path: PathBuf,
    /// How its pixels were read.
    pub interpretation: Interpretation,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum FileKind {
    Yaml,
    Pgm,
    Png,
}

fn file_kind(path: &Path) -> Option<FileKind> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "yaml" | "yml" => Some(FileKind::Yaml),
        "pgm" => Some(FileKind::Pgm),
        "png" => Some(FileKind::Png),
        _ => None,
    }
}

/// Reads a map_server YAML, or a bare PGM/PNG placed by `options.bare`.
pub fn load_map(path: &Path, options: &LoadOptions) -> Result<LoadedMap, MapFileError> {
    match file_kind(path) {
        Some(FileKind::Yaml) => {
            let text = std::fs::read_to_string(path).map_err(|e| fail(path, e))?;
            let yaml = MapYaml::parse(&text).map_err(|e| fail(path, e))?;
            let image_path = path
                .parent()
                .unwrap_or_else(|| Path::new("."))
                .join(&yaml.image);
            let grid = read_image(
                &image_path,
                &yaml.interpretation,
                yaml.resolution,
                yaml.origin,
                options.max_side_cells,
            )?;
            Ok(LoadedMap {
                grid,
                image_path,
                interpretation: yaml.interpretation,
            })
        }
        Some(FileKind::Pgm | FileKind::Png) => {
            let bare = options
                .bare
                .ok_or_else(|| fail(path, MapFileErrorKind::NeedsResolution))?;
            let interpretation = Interpretation::default();
            let grid = read_image(
                path,
                &interpretation,
                bare.resolution,
                bare.origin,
                options.max_side_cells,
            )?;
            Ok(LoadedMap {
                grid,
                image_path: path.to_owned(),
                interpretation,
            })
        }
        None => Err(fail(path, MapFileErrorKind::UnsupportedExtension)),
    }
}

fn read_image(
    path: &Path,
    interpretation: &Interpretation,
    resolution: f64,
    origin: [f64; 3],
    max_side: u32,
) -> Result<OccupancyGrid, MapFileError> {
    let image_error = |e: image::ImageError| fail(path, MapFileErrorKind::Image(e.to_string()));
    // Refuse an absurd file before reading it: ASCII PGM needs at most 4 bytes a pixel.
    let max_bytes = u64::from(max_side) * u64::from(max_side) * 4 + 4096;
    let len = std::fs::metadata(path).map_err(|e| fail(path, e))?.len();
    if len > max_bytes {
        return Err(fail(
            path,
            MapFileErrorKind::Image(format!("{len} bytes is larger than any allowed map")),
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| fail(path, e))?;
    let reader = || ImageReader::new(Cursor::new(&bytes)).with_guessed_format();
    let (width, height) = reader()
        .map_err(|e| fail(path, e))?
        .into_dimensions()
        .map_err(image_error)?;
    if width > max_side || height > max_side {
        return Err(fail(
            path,
            MapFileErrorKind::TooLarge {
                width,
                height,
                max: max_side,
            },
        ));
    }
    let mut limits = Limits::default();
    limits.max_image_width = Some(max_side);
    limits.max_image_height = Some(max_side);
    limits.max_alloc = Some(u64::from(width) * u64::from(height) * 8 + (1 << 20));
    let mut r = reader().map_err(|e| fail(path, e))?;
    r.limits(limits);
    let img = r.decode().map_err(image_error)?;
    let (grey, alpha) = grey_and_alpha(img);

    let geometry = GridGeometry::new(
        width,
        height,
        resolution,
        se2(origin[0], origin[1], origin[2]),
    )
    .map_err(|e| fail(path, e))?;
    let (w, h) = (width as usize, height as usize);
    let mut cells = vec![UNKNOWN; w * h];
    // Images store the top row first; grids store the lowest y first.
    for (img_row, src) in grey.chunks_exact(w.max(1)).take(h).enumerate() {
        let grid_row = h - 1 - img_row;
        let dst = &mut cells[grid_row * w..(grid_row + 1) * w];
        for (c, (d, &g)) in dst.iter_mut().zip(src).enumerate() {
            let a = alpha.as_ref().map_or(u8::MAX, |a| a[img_row * w + c]);
            *d = interpretation.cell(g, a);
        }
    }
    OccupancyGrid::new(geometry, cells).map_err(|e| fail(path, e))
}

/// Grey level (channels averaged, as map_server does) and alpha, if any, per pixel.
fn grey_and_alpha(img: DynamicImage) -> (Vec<u8>, Option<Vec<u8>>) {
    match img {
        DynamicImage::ImageLuma8(buf) => (buf.into_raw(), None),
        DynamicImage::ImageLumaA8(buf) => {
            let raw = buf.into_raw();
            let grey = raw.iter().step_by(2).copied().collect();
            let alpha = raw.iter().skip(1).step_by(2).copied().collect();
            (grey, Some(alpha))
        }
        other => {
            let has_alpha = other.color().has_alpha();
            let rgba = other.to_rgba8();
            let px = rgba.pixels();
            let grey = px
                .clone()
                .map(|p| ((u16::from(p[0]) + u16::from(p[1]) + u16::from(p[2])) / 3) as u8)
                .collect();
            let alpha = has_alpha.then(|| px.map(|p| p[3]).collect());
            (grey, alpha)
        }
    }
}

/// How to write a map.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SaveOptions {
    /// Trinary (map_saver's default) or scale; raw writes cell values as grey levels.
    pub mode: MapMode,
}

/// The two files a save wrote.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SavedMap {
    /// The YAML.
    pub yaml: PathBuf,
    /// The image beside it.
    pub image: PathBuf,
}

/// The YAML and image paths for an output path that names either of them.
/// `merged.yaml` → `merged.pgm`; `merged.png` → `merged.yaml` + `merged.png`.
pub fn output_paths(path: &Path) -> Result<SavedMap, MapFileError> {
    match file_kind(path) {
        Some(FileKind::Yaml) => Ok(SavedMap {
            yaml: path.to_owned(),
            image: path.with_extension("pgm"),
        }),
        Some(FileKind::Pgm | FileKind::Png) => Ok(SavedMap {
            yaml: path.with_extension("yaml"),
            image: path.to_owned(),
        }),
        None => Err(fail(path, MapFileErrorKind::UnsupportedExtension)),
    }
}

/// Writes a grid as a map_server pair at `path` (the YAML or the image; see [`output_paths`]).
/// Both files are written atomically, the image first, so the YAML never names a missing image.
pub fn save_map(
    grid: &OccupancyGrid,
    path: &Path,
    options: &SaveOptions,
) -> Result<SavedMap, MapFileError> {
    let out = output_paths(path)?;
    if let Some(dir) = out.image.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| fail(dir, e))?;
    }
    let interpretation = Interpretation {
        mode: options.mode,
        ..Interpretation::default()
    };
    let (w, h) = (grid.width() as usize, grid.height() as usize);
    let png = file_kind(&out.image) == Some(FileKind::Png);
    let shade: Box<dyn Fn(i8) -> u8> = match options.mode {
        MapMode::Trinary => Box::new(|v| Palette::MapSaverTrinary.shade(v)),
        MapMode::Scale => {
            let table = interpretation.inverse_table();
            // nav2's map_saver writes unknown as 205 in scale mode; in a PNG the alpha says it.
            Box::new(move |v| usize::try_from(v).map_or(205, |i| table[i.min(100)]))
        }
        MapMode::Raw => Box::new(|v| if v < 0 { u8::MAX } else { v as u8 }),
    };
    let with_alpha = png && options.mode == MapMode::Scale;
    let channels = if with_alpha { 2 } else { 1 };
    let mut pixels = Vec::with_capacity(w * h * channels);
    // Top row first in the image.
    for row in grid.cells().chunks_exact(w.max(1)).rev() {
        for &v in row {
            pixels.push(shade(v));
            if with_alpha {
                pixels.push(if v < 0 { 0 } else { u8::MAX });
            }
        }
    }
    let mut encoded = Vec::new();
    let color = if with_alpha {
        image::ExtendedColorType::La8
    } else {
        image::ExtendedColorType::L8
    };
    let result = if png {
        image::codecs::png::PngEncoder::new(&mut encoded).write_image(
            &pixels,
            grid.width(),
            grid.height(),
            color,
        )
    } else {
        use image::codecs::pnm::{PnmEncoder, PnmSubtype, SampleEncoding};
        PnmEncoder::new(&mut encoded)
            .with_subtype(PnmSubtype::Graymap(SampleEncoding::Binary))
            .write_image(&pixels, grid.width(), grid.height(), color)
    };
    result.map_err(|e| fail(&out.image, MapFileErrorKind::Image(e.to_string())))?;
    atomic_write(&out.image, &encoded).map_err(|e| fail(&out.image, e))?;

    let (x, y, yaw) = engine::geometry::xytheta(&grid.geometry().map_from_grid());
    let image_name = out
        .image
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let yaml = MapYaml {
        image: image_name,
        resolution: grid.geometry().res_m_per_cell(),
        origin: [x, y, yaw],
        interpretation,
    };
    atomic_write(&out.yaml, yaml.to_text().as_bytes()).map_err(|e| fail(&out.yaml, e))?;
    Ok(out)
}

#[cfg(test)]
mod tests;
