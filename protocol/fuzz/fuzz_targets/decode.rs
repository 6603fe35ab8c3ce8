//! Fuzzes `protocol::decode` (and applying decoded grid bodies).
//!
//! The first byte picks a mode: odd means "recompute the trailing CRC-32 first", so that
//! mutations get past the checksum and reach the decompressor, the body parser and the
//! validators; even feeds the bytes as they are.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::{Body, GridAssembler, decode};

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let mut bytes = rest.to_vec();
    if mode & 1 == 1 && bytes.len() >= 4 {
        let end = bytes.len() - 4;
        let crc = protocol::codec::crc32(&bytes[..end]);
        bytes[end..].copy_from_slice(&crc.to_le_bytes());
    }
    if let Ok(message) = decode(&bytes) {
        let body = match &message.body {
            Body::Grid(body) => Some(body),
            Body::Snapshot(snapshot) => Some(&snapshot.grid),
            _ => None,
        };
        if let Some(body) = body {
            let mut assembler = GridAssembler::new();
            let _refused_or_applied = assembler.apply(body);
        }
    }
});
