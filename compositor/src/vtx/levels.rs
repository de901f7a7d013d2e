//! The levels section of a `.vtx` file: one level's learned level-of-detail codes, after the
//! chunks, so a far view reads them and never the fine bricks.
//!
//! Layout of the section's payload (little endian), followed in the file by its length (u64)
//! and its CRC-32, and flagged in the header (flags bit 0):
//!
//! | bytes | what |
//! | --- | --- |
//! | 1, 1, 2 | the level stored (cells of `2^level` voxels), latent numbers per cell, zeros |
//! | 8 | the hash of the level-of-detail model that wrote the codes |
//! | 4 | occupied cells |
//! | … | zstd of: the level's cells occupied (one bit per cell of its lattice, x fastest, least significant bit first), then per occupied cell in lattice order its code ([`neural_model::lod::CellCode::to_bytes`]), plane by plane (every cell's first byte, then every cell's second, …) |
//!
//! A reader checks the counts against the lattice, the bytes against the budget and every code
//! (a mean σ that is not a finite number > 0 is corrupt) before using it.

use super::VtxError;
use neural_model::lod::{CellCode, FEATURES, STORED_BYTES, TOP_LEVEL};

/// One level's codes as a file stores them.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredLevel {
    /// Cells are `2^level` voxels per edge.
    pub level: u32,
    /// The hash of the model the codes are for.
    pub model_hash: u64,
    /// The occupied cells' lattice coordinates, in lattice order (x fastest).
    pub cells: Vec<[u32; 3]>,
    /// Their codes, in the same order.
    pub codes: Vec<CellCode>,
}

/// The level's lattice for a grid of `resolution`.
fn lattice(resolution: [usize; 3], level: u32) -> [usize; 3] {
    resolution.map(|n| n.div_ceil(1 << level).max(1))
}

/// The payload of the section holding `stored` for a grid of `resolution`; its cells must be in
/// lattice order.
pub fn encode_section(resolution: [usize; 3], stored: &StoredLevel) -> Vec<u8> {
    let cells = lattice(resolution, stored.level);
    let count: usize = cells.iter().product();
    let mut body = vec![0u8; count.div_ceil(8)];
    for c in &stored.cells {
        let i = c[0] as usize + cells[0] * (c[1] as usize + cells[1] * c[2] as usize);
        body[i / 8] |= 1 << (i % 8);
    }
    let bytes: Vec<[u8; STORED_BYTES]> = stored.codes.iter().map(CellCode::to_bytes).collect();
    for plane in 0..STORED_BYTES {
        body.extend(bytes.iter().map(|b| b[plane]));
    }
    let mut out = vec![stored.level as u8, FEATURES as u8, 0, 0];
    out.extend_from_slice(&stored.model_hash.to_le_bytes());
    out.extend_from_slice(&(stored.cells.len() as u32).to_le_bytes());
    out.extend(zstd::encode_all(&body[..], 19).expect("compressing into memory"));
    out
}

/// The stored level of a section's payload for a grid of `resolution`.
pub fn decode_section(resolution: [usize; 3], payload: &[u8]) -> Result<StoredLevel, VtxError> {
    let corrupt = |reason: String| VtxError::Corrupt {
        reason: format!("the levels section: {reason}"),
    };
    if payload.len() < 16 {
        return Err(corrupt(format!(
            "{} bytes, under its 16-byte head",
            payload.len()
        )));
    }
    let level = payload[0] as u32;
    if !(1..=TOP_LEVEL).contains(&level) || payload[2] != 0 || payload[3] != 0 {
        return Err(corrupt(format!(
            "level {level} is not one this build reads"
        )));
    }
    if payload[1] as usize != FEATURES {
        return Err(corrupt(format!(
            "codes of {} numbers, where this build's model reads {FEATURES}",
            payload[1]
        )));
    }
    let model_hash = u64::from_le_bytes(payload[4..12].try_into().expect("8 bytes"));
    let occupied = u32::from_le_bytes(payload[12..16].try_into().expect("4 bytes")) as usize;
    let cells = lattice(resolution, level);
    let count: u128 = cells.iter().map(|&n| n as u128).product();
    let bitmap = count.div_ceil(8);
    if occupied as u128 > count {
        return Err(corrupt(format!(
            "{occupied} occupied cells of a lattice of {count}"
        )));
    }
    let want = bitmap + occupied as u128 * STORED_BYTES as u128;
    voxel_grid::budget::check("the levels section of a .vtx file", want * 2)
        .map_err(|e| VtxError::Grid(e.into()))?;
    let mut body = Vec::with_capacity(want as usize);
    let mut decoder = zstd::stream::read::Decoder::new(&payload[16..])
        .map_err(|e| corrupt(format!("its body does not decompress: {e}")))?;
    // Read one byte past what it should hold, to tell a longer body from a whole one.
    std::io::Read::read_to_end(
        &mut std::io::Read::take(&mut decoder, want as u64 + 1),
        &mut body,
    )
    .map_err(|e| corrupt(format!("its body does not decompress: {e}")))?;
    if body.len() as u128 != want {
        return Err(corrupt(format!(
            "its body holds {} bytes, where {occupied} cells need {want}",
            body.len()
        )));
    }
    let (bits, planes) = body.split_at(bitmap as usize);
    let mut found = Vec::with_capacity(occupied);
    for (i, byte) in bits.iter().enumerate() {
        for k in 0..8 {
            if byte >> k & 1 == 1 {
                let c = 8 * i + k;
                if c as u128 >= count {
                    return Err(corrupt("a cell outside its lattice is occupied".to_owned()));
                }
                let u = voxel_grid::unflatten(c, cells);
                found.push([u[0] as u32, u[1] as u32, u[2] as u32]);
            }
        }
    }
    if found.len() != occupied {
        return Err(corrupt(format!(
            "{} cells are marked occupied, its head says {occupied}",
            found.len()
        )));
    }
    let codes = (0..occupied)
        .map(|c| {
            let bytes: [u8; STORED_BYTES] = std::array::from_fn(|p| planes[p * occupied + c]);
            CellCode::from_bytes(&bytes).ok_or_else(|| {
                corrupt(format!(
                    "cell {:?} has a mean optical depth that is not a finite number > 0",
                    found[c]
                ))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(StoredLevel {
        level,
        model_hash,
        cells: found,
        codes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn code(mean: f32, byte: u8) -> CellCode {
        CellCode::from_bytes(&std::array::from_fn(|i| match i {
            0..4 => mean.to_le_bytes()[i],
            4 => 40,
            5 => 200,
            _ => byte.wrapping_add(i as u8),
        }))
        .unwrap()
    }

    #[test]
    fn a_section_round_trips_and_refuses_what_a_writer_never_writes() {
        let stored = StoredLevel {
            level: 3,
            model_hash: 0x1234_5678_9abc_def0,
            cells: vec![[0, 0, 0], [2, 0, 0], [1, 1, 3]],
            codes: vec![code(0.5, 1), code(1e-6, 200), code(3.0, 77)],
        };
        let payload = encode_section([20, 9, 30], &stored);
        assert_eq!(decode_section([20, 9, 30], &payload).unwrap(), stored);
        // Another level, another code length, a lying count.
        let mut bad = payload.clone();
        bad[0] = 9;
        assert!(decode_section([20, 9, 30], &bad).is_err());
        let mut bad = payload.clone();
        bad[1] = 3;
        assert!(decode_section([20, 9, 30], &bad).is_err());
        let mut bad = payload.clone();
        bad[12] = 4;
        assert!(decode_section([20, 9, 30], &bad).is_err());
        assert!(decode_section([20, 9, 30], &payload[..payload.len() - 3]).is_err());
        // A grid whose lattice is smaller than the cells stored.
        assert!(decode_section([8, 8, 8], &payload).is_err());
    }
}
