//! `swarm-agent merge`: merge map files into one, with a report of where each map went.
//!
//! The report is the evaluation format (`../shared/eval/README.md`): per input `merged`,
//! `confidence` and `transform` `{x, y, theta}` taking that map's metric frame into the merged
//! frame (map 0's), or `null`; and `elapsed_ms` for the merge itself, from grids in memory to
//! transforms and merged grid, file reading and writing excluded.
//!
//! Maps bend (`engine::bend`) unless the options say rigid: `transform` stays each map's
//! rigid placement (the eval format), and `bend` says how much the map was corrected where
//! it has walls, with the pieces' poses when asked for.

use crate::fsutil::atomic_write;
use crate::mapfile::{self, LoadOptions, MapFileError, SaveOptions};
use engine::Se2;
use engine::align::PreparedMap;
use engine::bend::{self, Bend};
use engine::geometry::xytheta;
use engine::merge::{self, MergeError, MergeOptions, Placement};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What to merge and where to put it.
#[derive(Clone, Debug)]
pub struct MergeRequest {
    /// Map files; the first is the reference.
    pub inputs: Vec<PathBuf>,
    /// How to read them.
    pub load: LoadOptions,
    /// Known poses `map0_from_mapi`, as priors.
    pub known: Vec<(usize, Se2)>,
    /// Where to write the merged map (YAML or image path), if anywhere.
    pub output: Option<PathBuf>,
    /// Where to write the JSON report, if anywhere.
    pub report: Option<PathBuf>,
    /// Engine parameters.
    pub options: MergeOptions,
    /// Write each bent map's pieces' poses into the report.
    pub pieces: bool,
}

/// A merge of files failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MergeFilesError {
    /// A map could not be read or written.
    #[error(transparent)]
    Map(#[from] MapFileError),
    /// The engine failed.
    #[error("merge failed: {0}")]
    Merge(#[from] MergeError),
    /// A known pose names a map that was not given.
    #[error("--known-pose {index}: there are only {count} maps (indices 0..{count})")]
    KnownPoseIndex {
        /// The index given.
        index: usize,
        /// Maps given.
        count: usize,
    },
    /// At least one map is needed.
    #[error("no maps given")]
    NoMaps,
    /// The report could not be written.
    #[error("{}: {source}", path.display())]
    Report {
        /// The report path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// A transform in the report, `p_merged = R(theta) p_map + (x, y)`.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct TransformJson {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Radians.
    pub theta: f64,
}

impl From<&Se2> for TransformJson {
    fn from(t: &Se2) -> Self {
        let (x, y, theta) = xytheta(t);
        Self { x, y, theta }
    }
}

/// One map's line in the report.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct MapJson {
    /// The input path as given.
    pub input: String,
    /// Whether it was placed in the merged map.
    pub merged: bool,
    /// Confidence of the placement, 0..1.
    pub confidence: f64,
    /// `merged_from_map`, or null.
    pub transform: Option<TransformJson>,
    /// How the map was bent, when bending ran and the map was placed (not for map 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bend: Option<BendJson>,
}

/// What bending did to one map.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct BendJson {
    /// Whether the map was bent (else it stayed rigid, and `left_rigid` says why).
    pub bent: bool,
    /// `no_links`, `beyond_drift` or `no_better`; null when bent.
    pub left_rigid: Option<&'static str>,
    /// Nodes of its lattice of pieces.
    pub pieces: usize,
    /// Piece links used.
    pub links: usize,
    /// Largest shift from `transform` where the map has walls, metres.
    pub shift_m: f64,
    /// Largest turn from `transform` there, degrees.
    pub turn_deg: f64,
    /// Each piece's pose, when asked for: `at` (the node, in the map's frame) and the
    /// piece's own `merged_from_map`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nodes: Option<Vec<PieceJson>>,
}

/// One piece of a bent map.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PieceJson {
    /// The node's point in the map's frame, metres.
    pub at: [f64; 2],
    /// The piece's `merged_from_map`.
    pub transform: TransformJson,
}

impl BendJson {
    fn of(bend: &Bend, pieces: bool) -> Self {
        let w = &bend.warp;
        let (cols, rows) = w.shape();
        let nodes = pieces.then(|| {
            (0..rows)
                .flat_map(|r| (0..cols).map(move |c| (c, r)))
                .zip(w.nodes())
                .map(|((c, r), t)| {
                    let p = w.node_point(c, r);
                    PieceJson {
                        at: [p.x, p.y],
                        transform: TransformJson::from(t),
                    }
                })
                .collect()
        });
        Self {
            bent: bend.left_rigid.is_none(),
            left_rigid: bend.left_rigid.map(|r| match r {
                bend::Rigid::NoLinks => "no_links",
                bend::Rigid::BeyondDrift => "beyond_drift",
                bend::Rigid::NoBetter => "no_better",
            }),
            pieces: bend.nodes,
            links: bend.links,
            shift_m: bend.shift_m,
            turn_deg: bend.turn_rad.to_degrees(),
            nodes,
        }
    }
}

/// The report.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ReportJson {
    /// Index of the reference map (always 0).
    pub reference: usize,
    /// Milliseconds of merging, file I/O excluded.
    pub elapsed_ms: f64,
    /// One per input.
    pub maps: Vec<MapJson>,
}

fn report_of(
    inputs: &[PathBuf],
    placements: &[Placement],
    bends: &[Option<Bend>],
    pieces: bool,
    elapsed_ms: f64,
) -> ReportJson {
    ReportJson {
        reference: 0,
        elapsed_ms,
        maps: inputs
            .iter()
            .zip(placements)
            .enumerate()
            .map(|(i, (path, p))| MapJson {
                input: path.display().to_string(),
                merged: p.map0_from_map.is_some(),
                confidence: p.confidence,
                transform: p.map0_from_map.as_ref().map(TransformJson::from),
                bend: bends
                    .get(i)
                    .and_then(Option::as_ref)
                    .map(|b| BendJson::of(b, pieces)),
            })
            .collect(),
    }
}

/// Reads, merges and writes; returns the report (also written if asked).
pub fn merge_files(request: &MergeRequest) -> Result<ReportJson, MergeFilesError> {
    if request.inputs.is_empty() {
        return Err(MergeFilesError::NoMaps);
    }
    let n = request.inputs.len();
    let mut known = vec![None; n];
    for (index, t) in &request.known {
        let slot = known
            .get_mut(*index)
            .ok_or(MergeFilesError::KnownPoseIndex {
                index: *index,
                count: n,
            })?;
        *slot = Some(*t);
    }
    let grids = request
        .inputs
        .iter()
        .map(|p| mapfile::load_map(p, &request.load).map(|m| m.grid))
        .collect::<Result<Vec<_>, _>>()?;

    let started = Instant::now();
    let refs: Vec<&engine::OccupancyGrid> = grids.iter().collect();
    let res = merge::finest_resolution(&refs).ok_or(MergeFilesError::NoMaps)?;
    let prepared = prepare_all(&grids, res, &request.options)?;
    let prepared_at = started.elapsed();
    let prepared_refs: Vec<&PreparedMap> = prepared.iter().collect();
    let estimate = merge::estimate(
        &prepared_refs,
        &merge::Priors {
            known: &known,
            ..merge::Priors::default()
        },
        &request.options,
    )?;
    let estimated_at = started.elapsed();
    let merged = merge::compose_placed(&refs, &estimate, &request.options)?;
    let elapsed = started.elapsed();
    let elapsed_ms = elapsed.as_secs_f64() * 1e3;
    // One line a pair: for `-v`; a user sees the placements below.
    for pair in &estimate.pairs {
        let a = &pair.alignment;
        tracing::debug!(
            i = pair.i,
            j = pair.j,
            keypoints = ?a.keypoints,
            matches = a.matches,
            orb_inliers = a.orb_inliers,
            candidates = a.candidates,
            acceptance = format_args!("{:.3}", a.agreement.acceptance()),
            agree = a.agreement.agree,
            conflict = a.agreement.conflict,
            runner_up = format_args!("{:.3}", a.runner_up_ratio),
            cross = format_args!("{:.0}", a.agreement.cross_agree),
            overlap_cells = format_args!("{:.0}", a.agreement.overlap_cells),
            overlap = format_args!("{:.3}", a.agreement.overlap_share()),
            verdict = ?a.verdict,
            "pair aligned"
        );
    }
    tracing::debug!(
        prepare_ms = prepared_at.as_secs_f64() * 1e3,
        estimate_ms = (estimated_at - prepared_at).as_secs_f64() * 1e3,
        compose_ms = (elapsed - estimated_at).as_secs_f64() * 1e3,
        "merge timing"
    );

    for (i, p) in estimate.placements.iter().enumerate() {
        match p.map0_from_map {
            Some(t) => {
                let (x, y, th) = xytheta(&t);
                tracing::info!(
                    map = i,
                    x,
                    y,
                    theta = th,
                    confidence = p.confidence,
                    "placed"
                );
            }
            None => tracing::info!(map = i, "not merged: no verified link to map 0"),
        }
    }
    for (i, b) in estimate.bends.iter().enumerate() {
        if let Some(b) = b.as_ref().filter(|b| b.left_rigid.is_none()) {
            tracing::info!(
                map = i,
                pieces = b.nodes,
                links = b.links,
                shift_m = format_args!("{:.3}", b.shift_m),
                turn_deg = format_args!("{:.2}", b.turn_rad.to_degrees()),
                "bent"
            );
        }
    }
    let report = report_of(
        &request.inputs,
        &estimate.placements,
        &estimate.bends,
        request.pieces,
        elapsed_ms,
    );
    if let Some(out) = &request.output {
        let saved = mapfile::save_map(&merged, out, &SaveOptions::default())?;
        tracing::info!(yaml = %saved.yaml.display(), "merged map written");
    }
    if let Some(path) = &request.report {
        write_report(path, &report)?;
    }
    Ok(report)
}

/// Prepares every map (fields, features, everything a search uses: files have no priors, so
/// every pair is searched) at resolution `res`, one thread per map.
fn prepare_all(
    grids: &[engine::OccupancyGrid],
    res: f64,
    options: &MergeOptions,
) -> Result<Vec<PreparedMap>, MergeError> {
    let prepare = |g: &engine::OccupancyGrid| {
        let map = PreparedMap::new(merge::at_resolution(g, res), &options.align)?;
        map.build_search_parts();
        Ok(map)
    };
    std::thread::scope(|scope| {
        let handles: Vec<_> = grids
            .iter()
            .enumerate()
            .map(|(i, g)| {
                std::thread::Builder::new()
                    .name(format!("prepare-{i}"))
                    .spawn_scoped(scope, move || prepare(g))
            })
            .collect();
        handles
            .into_iter()
            .zip(grids)
            .map(|(h, g)| match h {
                Ok(h) => h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)),
                // No thread to be had: do it here.
                Err(_) => prepare(g),
            })
            .collect()
    })
}

fn write_report(path: &Path, report: &ReportJson) -> Result<(), MergeFilesError> {
    let err = |source| MergeFilesError::Report {
        path: path.to_owned(),
        source,
    };
    let mut text = serde_json::to_string_pretty(report).map_err(|e| err(e.into()))?;
    text.push('\n');
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    atomic_write(path, text.as_bytes()).map_err(err)
}
