//! Ray and throughput files: CSV for people, `.npy` for big batches.
//!
//! - Rays CSV: header `ox,oy,oz,dx,dy,dz`, one ray per row, world units (directions need not be
//!   normalised). Rays `.npy`: `[n, 6]` float32 or float64, the same columns.
//! - Beams: the same with a seventh column, `width` (world units, finite and > 0): header
//!   `ox,oy,oz,dx,dy,dz,width`, or `.npy` `[n, 7]` ([`crate::beam::Beam`]).
//! - Throughput CSV: header `tau,optical_depth,occluded`, one row per ray in input order, floats in
//!   the shortest form that reads back to the same f64, `occluded` as 0/1. Throughput `.npy`:
//!   `[n, 3]` float64, the same columns (float64 because optical depths can exceed f32's range).
//!   For beams the same columns hold the mean τ over the beam, its equivalent optical depth
//!   `−ln τ` and the occluded fraction in [0, 1].
//!
//! Parsing is parallel (the file is cut at line boundaries into one chunk per thread), and every
//! error names the file and the 1-based line.

use crate::beam::{Beam, BeamThroughput};
use crate::{DVec3, Ray, Throughput, TraceError};
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use voxel_grid::files::write_atomically;
use voxel_grid::io::{IoError, lowercase_extension, read_npy_matrix_of, write_npy_matrix_f64};

/// Errors from ray and throughput files.
#[derive(Debug, thiserror::Error)]
pub enum RaysFileError {
    #[error(transparent)]
    /// Reading or writing the file failed.
    Io(#[from] IoError),
    #[error(
        "'{path}' line 1: expected the header 'ox,oy,oz,dx,dy,dz' (or with ',width' for beams), found {found:?}"
    )]
    /// The CSV header is not `ox,oy,oz,dx,dy,dz` or `ox,oy,oz,dx,dy,dz,width`.
    BadHeader {
        /// The file.
        path: PathBuf,
        /// What the first line holds.
        found: String,
    },
    #[error("'{path}' line {line}: {reason}")]
    /// A CSV row that is not six numbers.
    BadRow {
        /// The file.
        path: PathBuf,
        /// The line, counting from 1.
        line: usize,
        /// What is wrong with it.
        reason: String,
    },
    #[error("'{path}' line {line}: {source}")]
    /// A row that is six (or seven) numbers but not a valid ray (or beam).
    BadRay {
        /// The file.
        path: PathBuf,
        /// The line (or `.npy` row), counting from 1.
        line: usize,
        /// Why the ray is invalid.
        source: TraceError,
    },
    #[error("'{path}' holds beams (a width column); this command traces rays")]
    /// A beams file where rays are needed.
    BeamsNotRays {
        /// The file.
        path: PathBuf,
    },
    #[error("'{path}' is not a ray file this tool knows: use a .csv or .npy extension")]
    /// The extension is neither `.csv` nor `.npy`.
    UnknownExtension {
        /// The file.
        path: PathBuf,
    },
}

impl RaysFileError {
    /// Whether the file (or the output path) is at fault rather than the machine.
    pub fn is_bad_input(&self) -> bool {
        match self {
            RaysFileError::Io(e) => e.is_bad_input(),
            _ => true,
        }
    }
}

/// Bytes of memory per byte of a rays CSV while it is read: the text, and at the densest
/// (`0,0,0,1,0,0` lines of 12 bytes) 56-byte rays.
const CSV_MEMORY_PER_BYTE: u128 = 6;

/// The ray file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RaysFormat {
    /// Comma-separated text with a header.
    Csv,
    /// A NumPy `[n, 6]` (rays) or `[n, 3]` (results) array.
    Npy,
}

impl RaysFormat {
    /// The format named by a path's extension.
    pub fn from_path(path: &Path) -> Result<Self, RaysFileError> {
        match lowercase_extension(path).as_deref() {
            Some("csv") => Ok(Self::Csv),
            Some("npy") => Ok(Self::Npy),
            _ => Err(RaysFileError::UnknownExtension {
                path: path.to_owned(),
            }),
        }
    }
}

/// What a rays file holds: rays, or beams when it has a width column.
#[derive(Debug, Clone, PartialEq)]
pub enum RaysOrBeams {
    /// Rays (six columns).
    Rays(Vec<Ray>),
    /// Beams (seven columns, the last the width).
    Beams(Vec<Beam>),
}

impl RaysOrBeams {
    /// How many rays or beams.
    pub fn len(&self) -> usize {
        match self {
            RaysOrBeams::Rays(r) => r.len(),
            RaysOrBeams::Beams(b) => b.len(),
        }
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Reads rays from a `.csv` or `.npy` file (a file of beams is an error).
pub fn read_rays(path: &Path) -> Result<Vec<Ray>, RaysFileError> {
    match read_rays_or_beams(path)? {
        RaysOrBeams::Rays(r) => Ok(r),
        RaysOrBeams::Beams(_) => Err(RaysFileError::BeamsNotRays {
            path: path.to_owned(),
        }),
    }
}

/// Reads rays, or beams (a seventh column, the width), from a `.csv` or `.npy` file.
pub fn read_rays_or_beams(path: &Path) -> Result<RaysOrBeams, RaysFileError> {
    match RaysFormat::from_path(path)? {
        RaysFormat::Csv => {
            let read_error = |source| IoError::Read {
                path: path.to_owned(),
                source,
            };
            let len = std::fs::metadata(path).map_err(read_error)?.len();
            voxel_grid::budget::check("the rays", len as u128 * CSV_MEMORY_PER_BYTE).map_err(
                |source| IoError::Memory {
                    path: path.to_owned(),
                    source,
                },
            )?;
            let bytes = std::fs::read(path).map_err(read_error)?;
            parse_rays_or_beams_csv(&bytes, path)
        }
        RaysFormat::Npy => {
            let (rows, columns, values) = read_npy_matrix_of(path, &[6, 7])?;
            let rows: Vec<&[f64]> = values.chunks_exact(columns).take(rows).collect();
            if columns == 6 {
                Ok(RaysOrBeams::Rays(
                    rows.par_iter()
                        .enumerate()
                        .map(|(r, v)| make_ray(v, path, r + 1))
                        .collect::<Result<_, _>>()?,
                ))
            } else {
                Ok(RaysOrBeams::Beams(
                    rows.par_iter()
                        .enumerate()
                        .map(|(r, v)| make_beam(v, path, r + 1))
                        .collect::<Result<_, _>>()?,
                ))
            }
        }
    }
}

fn make_ray(v: &[f64], path: &Path, line: usize) -> Result<Ray, RaysFileError> {
    Ray::new(DVec3::new(v[0], v[1], v[2]), DVec3::new(v[3], v[4], v[5])).map_err(|source| {
        RaysFileError::BadRay {
            path: path.to_owned(),
            line,
            source,
        }
    })
}

fn make_beam(v: &[f64], path: &Path, line: usize) -> Result<Beam, RaysFileError> {
    Beam::new(make_ray(v, path, line)?, v[6]).map_err(|source| RaysFileError::BadRay {
        path: path.to_owned(),
        line,
        source,
    })
}

/// Parses a rays CSV held in memory; `path` names it in errors (a file of beams is an error).
pub fn parse_rays_csv(bytes: &[u8], path: &Path) -> Result<Vec<Ray>, RaysFileError> {
    match parse_rays_or_beams_csv(bytes, path)? {
        RaysOrBeams::Rays(r) => Ok(r),
        RaysOrBeams::Beams(_) => Err(RaysFileError::BeamsNotRays {
            path: path.to_owned(),
        }),
    }
}

/// Parses a rays (or beams) CSV held in memory; `path` names it in errors.
pub fn parse_rays_or_beams_csv(bytes: &[u8], path: &Path) -> Result<RaysOrBeams, RaysFileError> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1;
        RaysFileError::BadRow {
            path: path.to_owned(),
            line,
            reason: "the line is not UTF-8 text".to_owned(),
        }
    })?;
    let (header, body) = text.split_once('\n').unwrap_or((text, ""));
    let header_fields: Vec<&str> = header
        .trim_end_matches('\r')
        .split(',')
        .map(str::trim)
        .collect();
    const RAY: [&str; 6] = ["ox", "oy", "oz", "dx", "dy", "dz"];
    let beams = if header_fields == RAY {
        false
    } else if header_fields.len() == 7 && header_fields[..6] == RAY && header_fields[6] == "width" {
        true
    } else {
        return Err(RaysFileError::BadHeader {
            path: path.to_owned(),
            found: header.trim_end().chars().take(80).collect(),
        });
    };
    let columns = if beams { 7 } else { 6 };
    let names = if beams {
        "ox,oy,oz,dx,dy,dz,width"
    } else {
        "ox,oy,oz,dx,dy,dz"
    };
    // Cut the body into chunks at line ends, one per thread or so, and note each chunk's first
    // line number.
    let chunks = line_chunks(body, rayon::current_num_threads() * 4);
    let parsed: Vec<Vec<([f64; 7], usize)>> = chunks
        .par_iter()
        .map(|&(first_line, chunk)| {
            let mut rows = Vec::with_capacity(chunk.len() / 60 + 1);
            for (k, line) in chunk.split('\n').enumerate() {
                let line = line.trim_end_matches('\r');
                if line.trim().is_empty() {
                    continue;
                }
                let line_no = first_line + k;
                let mut v = [0.0f64; 7];
                let mut fields = line.split(',');
                for (i, slot) in v.iter_mut().take(columns).enumerate() {
                    let field = fields.next().ok_or_else(|| RaysFileError::BadRow {
                        path: path.to_owned(),
                        line: line_no,
                        reason: format!("{i} fields, expected {columns} ({names})"),
                    })?;
                    *slot = field
                        .trim()
                        .parse::<f64>()
                        .map_err(|_| RaysFileError::BadRow {
                            path: path.to_owned(),
                            line: line_no,
                            reason: format!("field {} ({:?}) is not a number", i + 1, field.trim()),
                        })?;
                }
                if fields.next().is_some() {
                    return Err(RaysFileError::BadRow {
                        path: path.to_owned(),
                        line: line_no,
                        reason: format!("more than {columns} fields"),
                    });
                }
                rows.push((v, line_no));
            }
            Ok(rows)
        })
        .collect::<Result<_, RaysFileError>>()?;
    let rows = parsed.concat();
    Ok(if beams {
        RaysOrBeams::Beams(
            rows.par_iter()
                .map(|(v, line)| make_beam(v, path, *line))
                .collect::<Result<_, _>>()?,
        )
    } else {
        RaysOrBeams::Rays(
            rows.par_iter()
                .map(|(v, line)| make_ray(v, path, *line))
                .collect::<Result<_, _>>()?,
        )
    })
}

/// Splits `body` (which starts on file line 2) into about `parts` pieces at line boundaries,
/// returning each piece with the file line number of its first line.
fn line_chunks(body: &str, parts: usize) -> Vec<(usize, &str)> {
    let target = body.len().div_ceil(parts.max(1)).max(1);
    let mut out = Vec::new();
    let mut start = 0;
    let mut line = 2;
    while start < body.len() {
        let mut end = (start + target).min(body.len());
        if end < body.len() {
            // Search bytes: `end` may fall inside a multi-byte character; a '\n' never does.
            end = match body.as_bytes()[end..].iter().position(|&b| b == b'\n') {
                Some(p) => end + p,
                None => body.len(),
            };
        }
        let piece = &body[start..end];
        out.push((line, piece));
        line += piece.matches('\n').count() + 1;
        start = end + 1;
    }
    out
}

/// The `tau,optical_depth,occluded` header and one row per result, written by `row`, rows
/// formatted in parallel.
fn csv_rows<T: Sync>(
    results: &[T],
    row: impl Fn(&mut Vec<u8>, &T) -> std::io::Result<()> + Sync,
) -> Vec<u8> {
    let pieces: Vec<Vec<u8>> = results
        .par_chunks(4096)
        .map(|chunk| {
            let mut s = Vec::with_capacity(chunk.len() * 48);
            for t in chunk {
                row(&mut s, t).expect("writing to memory");
            }
            s
        })
        .collect();
    let mut out = b"tau,optical_depth,occluded\n".to_vec();
    for p in pieces {
        out.extend_from_slice(&p);
    }
    out
}

/// The throughput CSV text.
pub fn throughput_csv(results: &[Throughput]) -> Vec<u8> {
    csv_rows(results, |s, t| {
        writeln!(s, "{},{},{}", t.tau, t.optical_depth, t.occluded as u8)
    })
}

/// The throughput CSV text of beams: mean τ, `−ln τ`, occluded fraction.
pub fn beam_throughput_csv(results: &[BeamThroughput]) -> Vec<u8> {
    csv_rows(results, |s, t| {
        writeln!(s, "{},{},{}", t.tau, t.optical_depth(), t.occluded)
    })
}

/// Writes beams' throughputs to a `.csv` or `.npy` file, atomically (the columns of
/// [`beam_throughput_csv`]).
pub fn write_beam_throughputs(
    path: &Path,
    results: &[BeamThroughput],
) -> Result<(), RaysFileError> {
    match RaysFormat::from_path(path)? {
        RaysFormat::Csv => {
            let text = beam_throughput_csv(results);
            write_atomically(path, |w| w.write_all(&text)).map_err(IoError::from)?;
        }
        RaysFormat::Npy => {
            let values: Vec<f64> = results
                .iter()
                .flat_map(|t| [t.tau, t.optical_depth(), t.occluded])
                .collect();
            write_npy_matrix_f64(path, results.len(), 3, &values)?;
        }
    }
    Ok(())
}

/// Writes throughputs to a `.csv` or `.npy` file, atomically.
pub fn write_throughputs(path: &Path, results: &[Throughput]) -> Result<(), RaysFileError> {
    match RaysFormat::from_path(path)? {
        RaysFormat::Csv => {
            let text = throughput_csv(results);
            write_atomically(path, |w| w.write_all(&text)).map_err(IoError::from)?;
        }
        RaysFormat::Npy => {
            let values: Vec<f64> = results
                .iter()
                .flat_map(|t| [t.tau, t.optical_depth, t.occluded as u8 as f64])
                .collect();
            write_npy_matrix_f64(path, results.len(), 3, &values)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_parses_in_order_and_names_bad_lines() {
        let mut text = String::from("ox,oy,oz,dx,dy,dz\r\n");
        for i in 0..1000 {
            text.push_str(&format!("{i},0,0,1,0,0\r\n"));
        }
        let rays = parse_rays_csv(text.as_bytes(), Path::new("r.csv")).unwrap();
        assert_eq!(rays.len(), 1000);
        assert!(
            rays.iter()
                .enumerate()
                .all(|(i, r)| r.origin().x == i as f64)
        );

        let bad = |body: &str| {
            parse_rays_csv(
                format!("ox,oy,oz,dx,dy,dz\n{body}").as_bytes(),
                Path::new("r.csv"),
            )
        };
        let e = bad("0,0,0,1,0,0\n0,0,0,1,0\n").unwrap_err();
        assert!(matches!(e, RaysFileError::BadRow { line: 3, .. }), "{e}");
        let e = bad("0,0,0,1,0,0\n0,0,0,1,x,0\n").unwrap_err();
        assert!(
            e.to_string().contains("line 3") && e.to_string().contains("\"x\""),
            "{e}"
        );
        let e = bad("0,0,nan,1,0,0\n").unwrap_err();
        assert!(
            matches!(
                e,
                RaysFileError::BadRay {
                    line: 2,
                    source: TraceError::NonFiniteOrigin { .. },
                    ..
                }
            ),
            "{e}"
        );
        let e = bad("0,0,0,inf,0,0\n").unwrap_err();
        assert!(matches!(
            e,
            RaysFileError::BadRay {
                source: TraceError::NonFiniteDirection { .. },
                ..
            }
        ));
        let e = bad("0,0,0,0,0,0\n").unwrap_err();
        assert!(matches!(
            e,
            RaysFileError::BadRay {
                source: TraceError::ZeroDirection,
                ..
            }
        ));
        let e = bad("0,0,0,1,0,0,7\n").unwrap_err();
        assert!(matches!(e, RaysFileError::BadRow { line: 2, .. }));
        let e = parse_rays_csv(b"x,y,z\n", Path::new("r.csv")).unwrap_err();
        assert!(matches!(e, RaysFileError::BadHeader { .. }));
        assert_eq!(
            parse_rays_csv(b"ox,oy,oz,dx,dy,dz\n", Path::new("r.csv"))
                .unwrap()
                .len(),
            0
        );
    }

    #[test]
    fn line_chunks_cover_every_line_once() {
        let body = (0..97)
            .map(|i| format!("line{i}"))
            .collect::<Vec<_>>()
            .join("\n");
        for parts in [1, 2, 7, 50, 500] {
            let chunks = line_chunks(&body, parts);
            let mut seen = Vec::new();
            for (first, piece) in chunks {
                for (k, l) in piece.split('\n').enumerate() {
                    assert_eq!(l, format!("line{}", first + k - 2));
                    seen.push(first + k);
                }
            }
            assert_eq!(seen, (2..99).collect::<Vec<_>>());
        }
    }

    #[test]
    fn throughput_csv_round_trips_floats() {
        let t = Throughput {
            tau: 0.1 + 0.2,
            optical_depth: 1.2039728043259361,
            occluded: true,
            voxels_visited: 3,
        };
        let text = String::from_utf8(throughput_csv(&[t, Throughput::CLEAR])).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "tau,optical_depth,occluded");
        let f: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(f[0].parse::<f64>().unwrap(), 0.1 + 0.2);
        assert_eq!(f[1].parse::<f64>().unwrap(), 1.2039728043259361);
        assert_eq!(f[2], "1");
        assert_eq!(lines[2], "1,0,0");
    }
}
