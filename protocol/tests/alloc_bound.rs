//! Decoding hostile bytes allocates within the limits.
//!
//! This test binary counts its allocations with a global allocator that forwards to the
//! system allocator; that shim is the only `unsafe` in the crate's code and exists only here.
// Test and benchmark code: a panic is how it reports a failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]
#![allow(unsafe_code)]

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use protocol::{
    Body, GridEncoder, GridEncoderConfig, GridSnapshot, MAX_DECOMPRESSED_BYTES, Meta, Pose2,
    RobotId, decode, encode,
};
use protocol::{PROTOCOL_MAJOR, PROTOCOL_MINOR};
use support::frame_raw;

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call unchanged to `System`, only counting sizes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let now = CURRENT.fetch_add(layout.size(), Ordering::SeqCst) + layout.size();
        PEAK.fetch_max(now, Ordering::SeqCst);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        CURRENT.fetch_sub(layout.size(), Ordering::SeqCst);
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Tests in this binary run one at a time so the counters mean something.
static SERIAL: Mutex<()> = Mutex::new(());

/// Peak bytes allocated above the current level while running `f`.
fn peak_during(f: impl FnOnce()) -> usize {
    let base = CURRENT.load(Ordering::SeqCst);
    PEAK.store(base, Ordering::SeqCst);
    f();
    PEAK.load(Ordering::SeqCst).saturating_sub(base)
}

fn frame(kind: u8, compression: u8, raw_len: u32, body: &[u8]) -> Vec<u8> {
    frame_raw(
        kind,
        compression,
        raw_len,
        body,
        PROTOCOL_MAJOR,
        PROTOCOL_MINOR,
    )
}

fn claim(kind: u8, prefix: &[u8], count: u64) -> Vec<u8> {
    let mut raw = prefix.to_vec();
    raw.push(253);
    raw.extend_from_slice(&count.to_le_bytes());
    raw.extend_from_slice(&[0; 64]);
    frame(kind, 0, raw.len() as u32, &raw)
}

#[test]
fn hostile_count_claims_allocate_almost_nothing() {
    let _serial = SERIAL.lock().unwrap();
    let cases = [
        claim(2, &[0], 1 << 32),
        claim(4, &[], 1 << 32),
        claim(4, &[1], 1 << 40),
        claim(2, &[0], u64::MAX),
    ];
    for case in cases {
        let peak = peak_during(|| assert!(decode(&case).is_err()));
        assert!(peak < 64 * 1024, "peak {peak} bytes");
    }
}

#[test]
fn a_lying_header_allocates_at_most_the_declared_bounded_size() {
    let _serial = SERIAL.lock().unwrap();
    // The header and the zstd frame both claim MAX_DECOMPRESSED_BYTES; the frame is garbage.
    let mut lying = zstd::bulk::compress(&vec![0u8; MAX_DECOMPRESSED_BYTES], 1).unwrap();
    let len = lying.len();
    lying[len / 2] ^= 0xFF;
    lying.truncate(len - 2);
    let message = frame(1, 1, MAX_DECOMPRESSED_BYTES as u32, &lying);
    let peak = peak_during(|| assert!(decode(&message).is_err()));
    assert!(
        peak <= MAX_DECOMPRESSED_BYTES + 1024 * 1024,
        "peak {peak} bytes"
    );
}

#[test]
fn decoding_a_real_sized_keyframe_allocates_a_few_times_its_size() {
    let _serial = SERIAL.lock().unwrap();
    let mut grid = GridSnapshot::unknown(1000, 1000, 0.05, Pose2::default());
    for (i, cell) in grid.cells.iter_mut().enumerate() {
        *cell = if i % 13 == 0 { 100 } else { 0 };
    }
    let body = GridEncoder::new(GridEncoderConfig::default())
        .keyframe(&grid)
        .unwrap();
    let meta = Meta {
        sender: RobotId::new("r").unwrap(),
        map_epoch: 0,
        seq: 0,
        stamp_nanos: 0,
    };
    let bytes = encode(&meta, &Body::Grid(body)).unwrap();
    let peak = peak_during(|| {
        decode(&bytes).unwrap();
    });
    // Inflated body (about 0.3 MB of trinary tiles) plus the decoded copy.
    assert!(peak < 4 * 1024 * 1024, "peak {peak} bytes");
}
