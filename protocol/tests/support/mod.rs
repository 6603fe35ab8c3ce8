//! Shared by tests, benches and examples: real maps and a simulated exploration stream.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::collections::VecDeque;

use protocol::codec::crc32;
use protocol::{Body, GridEncoder, GridEncoderConfig, GridSnapshot, Meta, Pose2, RobotId, encode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The real maps under `fixtures/maps`.
pub const MAPS: [&str; 4] = [
    "freiburg_079_corrected",
    "fhw_corrected",
    "belgioioso_corrected",
    "hbrs_c069",
];

fn maps_dir() -> String {
    concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/maps").to_owned()
}

/// Loads a map_server pair (trinary thresholds of the YAML, rows flipped to ROS order).
pub fn load_map(name: &str) -> GridSnapshot {
    let yaml = std::fs::read_to_string(format!("{}/{name}.yaml", maps_dir())).unwrap();
    let field = |key: &str| {
        yaml.lines()
            .find_map(|line| line.strip_prefix(key))
            .unwrap()
            .trim()
            .to_owned()
    };
    let image_name = field("image:");
    let res: f64 = field("resolution:").parse().unwrap();
    let origin: Vec<f64> = field("origin:")
        .trim_matches(|c| c == '[' || c == ']')
        .split(',')
        .map(|v| v.trim().parse().unwrap())
        .collect();
    let occupied: f64 = field("occupied_thresh:").parse().unwrap();
    let free: f64 = field("free_thresh:").parse().unwrap();
    let image = image::open(format!("{}/{image_name}", maps_dir()))
        .unwrap()
        .to_luma8();
    let (width, height) = image.dimensions();
    let mut cells = vec![-1i8; (width * height) as usize];
    for (x, y, pixel) in image.enumerate_pixels() {
        let p = (255.0 - f64::from(pixel.0[0])) / 255.0;
        let value = if p > occupied {
            100
        } else if p < free {
            0
        } else {
            -1
        };
        let row = height - 1 - y;
        cells[(row * width + x) as usize] = value;
    }
    GridSnapshot {
        width,
        height,
        res_m_per_cell: res,
        origin: Pose2::new(origin[0], origin[1], origin[2]),
        revision: 1,
        cells,
    }
}

/// Copies `src` (cols `c0..c0+w`, rows `r0..r0+h`) into `dst` at (`dc`, `dr`).
fn blit(
    dst: &mut GridSnapshot,
    src: &GridSnapshot,
    (c0, r0, w, h): (u32, u32, u32, u32),
    (dc, dr): (u32, u32),
) {
    for r in 0..h {
        for c in 0..w {
            let v = src.cells[((r0 + r) * src.width + c0 + c) as usize];
            dst.cells[((dr + r) * dst.width + dc + c) as usize] = v;
        }
    }
}

/// A real map in a 1000x1000 grid: centred on an unknown canvas, cropped where it is larger
/// (as a SLAM system's fixed-size map holds a building).
pub fn padded_1000(name: &str) -> GridSnapshot {
    let map = load_map(name);
    let mut grid = GridSnapshot::unknown(1000, 1000, map.res_m_per_cell, map.origin);
    grid.revision = 1;
    let (w, h) = (map.width.min(1000), map.height.min(1000));
    let (c0, r0) = ((map.width - w) / 2, (map.height - h) / 2);
    blit(
        &mut grid,
        &map,
        (c0, r0, w, h),
        ((1000 - w) / 2, (1000 - h) / 2),
    );
    grid
}

/// A 1000x1000 grid filled with real map content without repeats or margins (the hardest
/// case): FHW (585 columns) beside Belgioioso (415 columns), 1000 rows of each.
pub fn dense_1000() -> GridSnapshot {
    let fhw = load_map("fhw_corrected");
    let bel = load_map("belgioioso_corrected");
    let mut grid = GridSnapshot::unknown(1000, 1000, 0.05, Pose2::new(-10.0, -20.0, 0.0));
    grid.revision = 1;
    blit(&mut grid, &fhw, (0, 300, 585, 1000), (0, 0));
    blit(&mut grid, &bel, (100, 450, 415, 1000), (585, 0));
    grid
}

/// A robot revealing a real map scan by scan: 360 beams of 8 m from positions along a path
/// through free space, moving 1 cell (5 cm) per update, that is 1 m/s at 20 updates/s.
pub struct Explorer {
    truth: GridSnapshot,
    /// What the robot has seen so far.
    pub seen: GridSnapshot,
    safe: Vec<bool>,
    reachable: Vec<usize>,
    path: VecDeque<usize>,
    at: usize,
    rng: ChaCha8Rng,
}

const BEAMS: usize = 360;
const RANGE_CELLS: f64 = 160.0;
const CLEARANCE: i64 = 4;

impl Explorer {
    pub fn new(truth: GridSnapshot, seed: u64) -> Self {
        let (w, h) = (truth.width as i64, truth.height as i64);
        let mut safe = vec![false; truth.cells.len()];
        for r in 0..h {
            for c in 0..w {
                let mut ok = true;
                'near: for dr in -CLEARANCE..=CLEARANCE {
                    for dc in -CLEARANCE..=CLEARANCE {
                        let (rr, cc) = (r + dr, c + dc);
                        if rr < 0
                            || cc < 0
                            || rr >= h
                            || cc >= w
                            || truth.cells[(rr * w + cc) as usize] != 0
                        {
                            ok = false;
                            break 'near;
                        }
                    }
                }
                safe[(r * w + c) as usize] = ok;
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Start in the largest region of safe cells reachable from a random safe cell.
        let candidates: Vec<usize> = (0..safe.len()).filter(|&i| safe[i]).collect();
        let mut best: Vec<usize> = Vec::new();
        for _ in 0..8 {
            let start = candidates[rng.random_range(0..candidates.len())];
            let region = flood(&safe, truth.width as usize, start);
            if region.len() > best.len() {
                best = region;
            }
        }
        let at = best[0];
        let mut seen = truth.clone();
        seen.cells.fill(-1);
        seen.revision = 0;
        Self {
            truth,
            seen,
            safe,
            reachable: best,
            path: VecDeque::new(),
            at,
            rng,
        }
    }

    /// Moves one cell along the path (planning a new leg to a random reachable cell when
    /// needed), scans, and returns the grid seen so far with its revision bumped.
    pub fn step(&mut self) -> &GridSnapshot {
        while self.path.is_empty() {
            let goal = self.reachable[self.rng.random_range(0..self.reachable.len())];
            self.path = bfs_path(&self.safe, self.truth.width as usize, self.at, goal);
        }
        if let Some(next) = self.path.pop_front() {
            self.at = next;
        }
        self.scan();
        self.seen.revision += 1;
        &self.seen
    }

    fn scan(&mut self) {
        let w = self.truth.width as usize;
        let (x0, y0) = ((self.at % w) as f64 + 0.5, (self.at / w) as f64 + 0.5);
        for beam in 0..BEAMS {
            let angle = beam as f64 * std::f64::consts::TAU / BEAMS as f64;
            let (dy, dx) = angle.sin_cos();
            let mut t = 0.0;
            while t < RANGE_CELLS {
                let (x, y) = (x0 + dx * t, y0 + dy * t);
                if x < 0.0
                    || y < 0.0
                    || x >= self.truth.width as f64
                    || y >= self.truth.height as f64
                {
                    break;
                }
                let i = y as usize * w + x as usize;
                let truth = self.truth.cells[i];
                if truth == -1 {
                    break;
                }
                self.seen.cells[i] = truth;
                if truth == 100 {
                    break;
                }
                t += 0.5;
            }
        }
    }
}

fn neighbours(i: usize, w: usize, n: usize) -> impl Iterator<Item = usize> {
    let (c, r) = (i % w, i / w);
    [
        (c > 0).then(|| i - 1),
        (c + 1 < w).then(|| i + 1),
        (r > 0).then(|| i - w),
        (i + w < n).then(|| i + w),
    ]
    .into_iter()
    .flatten()
}

fn flood(safe: &[bool], w: usize, start: usize) -> Vec<usize> {
    let mut seen = vec![false; safe.len()];
    let mut queue = VecDeque::from([start]);
    seen[start] = true;
    let mut out = Vec::new();
    while let Some(i) = queue.pop_front() {
        out.push(i);
        for j in neighbours(i, w, safe.len()) {
            if safe[j] && !seen[j] {
                seen[j] = true;
                queue.push_back(j);
            }
        }
    }
    out
}

fn bfs_path(safe: &[bool], w: usize, from: usize, to: usize) -> VecDeque<usize> {
    let mut prev = vec![usize::MAX; safe.len()];
    let mut queue = VecDeque::from([from]);
    prev[from] = from;
    while let Some(i) = queue.pop_front() {
        if i == to {
            break;
        }
        for j in neighbours(i, w, safe.len()) {
            if safe[j] && prev[j] == usize::MAX {
                prev[j] = i;
                queue.push_back(j);
            }
        }
    }
    let mut path = VecDeque::new();
    if prev[to] == usize::MAX {
        return path;
    }
    let mut i = to;
    while i != from {
        path.push_front(i);
        i = prev[i];
    }
    path
}

/// Bytes of a simulated grid stream.
#[derive(Debug, Default, Clone, Copy)]
pub struct StreamStats {
    pub updates: u64,
    pub keyframes: u64,
    pub deltas: u64,
    pub keyframe_bytes: u64,
    pub delta_bytes: u64,
    /// Bytes of sending the raw grid at every update.
    pub raw_bytes: u64,
}

impl StreamStats {
    pub fn ratio(&self) -> f64 {
        (self.keyframe_bytes + self.delta_bytes) as f64 / self.raw_bytes as f64
    }
}

/// Explores `truth` for `updates` updates, encoding every grid body into a full message;
/// calls `each` with every encoded message.
pub fn simulate_stream(
    truth: GridSnapshot,
    updates: u64,
    config: GridEncoderConfig,
    mut each: impl FnMut(&[u8]),
) -> (StreamStats, GridSnapshot) {
    let raw_per_update = truth.cells.len() as u64;
    let mut explorer = Explorer::new(truth, 7);
    let mut encoder = GridEncoder::new(config);
    let mut stats = StreamStats::default();
    let sender = RobotId::new("explorer").unwrap();
    for seq in 0..updates {
        let grid = explorer.step();
        stats.updates += 1;
        stats.raw_bytes += raw_per_update;
        if let Some(body) = encoder.next(grid).unwrap() {
            let keyframe = body.is_keyframe();
            let meta = Meta {
                sender: sender.clone(),
                map_epoch: 1,
                seq,
                stamp_nanos: seq * 50_000_000,
            };
            let bytes = encode(&meta, &Body::Grid(body)).unwrap();
            if keyframe {
                stats.keyframes += 1;
                stats.keyframe_bytes += bytes.len() as u64;
            } else {
                stats.deltas += 1;
                stats.delta_bytes += bytes.len() as u64;
            }
            each(&bytes);
        }
    }
    (stats, explorer.seen.clone())
}

/// Frames `body` by hand as the envelope layout says (sender `robot-7`, epoch 1, seq 2,
/// stamp 3), with any sizes and versions, so tests can build messages the encoder never would.
pub fn frame_raw(
    kind: u8,
    compression: u8,
    raw_len: u32,
    body: &[u8],
    major: u8,
    minor: u16,
) -> Vec<u8> {
    let id = b"robot-7";
    let mut out = b"SWRM".to_vec();
    out.push(major);
    out.extend_from_slice(&minor.to_le_bytes());
    out.push(kind);
    out.push(compression);
    out.push(id.len() as u8);
    out.extend_from_slice(id);
    out.extend_from_slice(&1u64.to_le_bytes());
    out.extend_from_slice(&2u64.to_le_bytes());
    out.extend_from_slice(&3u64.to_le_bytes());
    out.extend_from_slice(&raw_len.to_le_bytes());
    out.extend_from_slice(&(body.len() as u32).to_le_bytes());
    out.extend_from_slice(body);
    let crc = crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// The raw (uncompressed) body of a valid message, read by the envelope layout.
pub fn raw_body_of(message: &[u8]) -> Vec<u8> {
    let id_len = message[9] as usize;
    let at = 10 + id_len + 24;
    let raw_len = u32::from_le_bytes(message[at..at + 4].try_into().unwrap()) as usize;
    let body = &message[at + 8..message.len() - 4];
    match message[8] {
        0 => body.to_vec(),
        _ => zstd::bulk::decompress(body, raw_len).unwrap(),
    }
}
