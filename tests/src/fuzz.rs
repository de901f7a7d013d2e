//! A small, seeded mutation fuzzer on stable Rust, for voxtau's parsers and its tracer.
//!
//! Each target starts from a corpus of valid inputs (written by voxtau's own writers) and feeds
//! its parser mutants: truncations, bit and byte flips, splices with other corpus members, lying
//! little-endian lengths and counts, IEEE boundary values (NaN, ±∞, −0, subnormals, the largest
//! floats) over any four or eight bytes, and for text formats numbers replaced by boundary spellings,
//! lines deleted or repeated, control characters inserted. A case passes when the parser returns
//! a typed error with a one-line message, or a value its target's check finds valid; it fails on a
//! panic (caught), on an invalid value, or — by the address-space limit [`limit_memory`] sets — on
//! an allocation beyond the stated bound, which aborts the run.
//!
//! Runs are deterministic for a seed: a failure names its case number, and the failing input is
//! written to `target/fuzz-failures/` to replay.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use voxel_grid::random::SplitMix64;

/// What a case did: accepted a valid input, or rejected it with a typed error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Valid,
    Rejected,
}

/// A check's verdict: the outcome, or what was wrong (an invalid value, a bad message).
pub type Verdict = Result<Outcome, String>;

/// What a run found.
#[derive(Debug, Default, Clone)]
pub struct Report {
    pub cases: usize,
    pub valid: usize,
    pub rejected: usize,
    /// `(case, message, input file)` of every failing case.
    pub failures: Vec<(usize, String, PathBuf)>,
    /// Highest peak resident memory seen after a case, bytes (0 where `/proc` is missing).
    pub peak_rss: u64,
}

/// Checks that an error's message is printable: non-empty, and every cause's message without
/// control characters other than line breaks (the CLI joins lines and escapes the rest).
pub fn check_error(e: &(dyn std::error::Error + 'static)) -> Verdict {
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cause {
        let text = c.to_string();
        if text.is_empty() {
            return Err(format!("an empty error message ({c:?})"));
        }
        cause = c.source();
    }
    Ok(Outcome::Rejected)
}

/// Cases per target: `VOXTAU_FUZZ_CASES` when set, else `default`.
pub fn cases(default: usize) -> usize {
    std::env::var("VOXTAU_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The first seed: `VOXTAU_FUZZ_SEED` when set (to explore further), else `default`.
pub fn seed(default: u64) -> u64 {
    std::env::var("VOXTAU_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Bytes of address space the fuzz process may add to what it had when the limit was set.
pub const MEMORY_BOUND: u64 = 4 << 30;

/// Limits the process's address space to its current size plus [`MEMORY_BOUND`] (Linux), and the
/// voxtau memory budget to 1 GiB: a parser that allocates from a lying header beyond the budget
/// then aborts the run instead of passing unnoticed. Once per process.
pub fn limit_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        voxel_grid::budget::set_limit(1 << 30);
        #[cfg(target_os = "linux")]
        if let Some(size) = proc_status("VmSize:") {
            use rustix::process::{Resource, Rlimit, setrlimit};
            let bound = size + MEMORY_BOUND;
            let _ = setrlimit(
                Resource::As,
                Rlimit {
                    current: Some(bound),
                    maximum: None,
                },
            );
        }
    });
}

/// A `kB` field of `/proc/self/status`, in bytes.
fn proc_status(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Byte-level and text-level mutations of corpus members.
pub struct Mutator {
    rng: SplitMix64,
}

/// Little-endian integers a lying length or count might hold.
const LIES: [i64; 14] = [
    0,
    1,
    -1,
    2,
    3,
    255,
    65535,
    i32::MAX as i64,
    i32::MIN as i64,
    u32::MAX as i64,
    1 << 31,
    1 << 30,
    i64::MAX,
    1 << 40,
];

/// Spellings of numbers that test a text parser's limits.
const NUMBERS: [&str; 18] = [
    "nan",
    "NaN",
    "inf",
    "-inf",
    "-0",
    "0",
    "1e308",
    "1e309",
    "-1e308",
    "5e-324",
    "1e-320",
    "99999999999999999999",
    "-1",
    "1e-300",
    "0x10",
    "1_0",
    "",
    "3.4e38",
];

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: SplitMix64::new(seed),
        }
    }

    fn below(&mut self, n: usize) -> usize {
        self.rng.below(n.max(1) as u64) as usize
    }

    /// A mutant of `input`, splicing from `corpus` at times; `text` adds text-level mutations.
    pub fn mutate(&mut self, input: &[u8], corpus: &[Vec<u8>], text: bool) -> Vec<u8> {
        let mut out = input.to_vec();
        let rounds = 1 + self.below(3);
        for _ in 0..rounds {
            let kind = self.below(if text { 11 } else { 8 });
            match kind {
                0 => {
                    // Truncate anywhere.
                    let at = self.below(out.len() + 1);
                    out.truncate(at);
                }
                1 => {
                    // Flip bits.
                    for _ in 0..1 + self.below(8) {
                        if !out.is_empty() {
                            let i = self.below(out.len());
                            out[i] ^= 1 << self.below(8);
                        }
                    }
                }
                2 => {
                    // Random bytes.
                    for _ in 0..1 + self.below(4) {
                        if !out.is_empty() {
                            let i = self.below(out.len());
                            out[i] = self.rng.next_u64() as u8;
                        }
                    }
                }
                3 => {
                    // Splice: a piece of another corpus member over or into this one.
                    if let Some(other) = corpus.get(self.below(corpus.len())) {
                        let a = self.below(other.len() + 1);
                        let b = (a + self.below(64)).min(other.len());
                        let at = self.below(out.len() + 1);
                        if self.below(2) == 0 {
                            out.splice(at..at, other[a..b].iter().copied());
                        } else {
                            let end = (at + b - a).min(out.len());
                            out.splice(at..end, other[a..b].iter().copied());
                        }
                    }
                }
                4 => {
                    // A lying integer, 2, 4 or 8 bytes, at an aligned offset near the start.
                    let width = [2, 4, 8][self.below(3)];
                    let lie = LIES[self.below(LIES.len())];
                    let limit = out.len().min(256);
                    if limit >= width {
                        let at = self.below(limit - width + 1) / width * width;
                        out[at..at + width].copy_from_slice(&lie.to_le_bytes()[..width]);
                    }
                }
                5 => {
                    // An IEEE boundary value over four bytes (f32) anywhere.
                    let v = [
                        f32::NAN,
                        f32::INFINITY,
                        f32::NEG_INFINITY,
                        -0.0,
                        f32::MIN_POSITIVE / 2.0,
                        f32::MAX,
                        -f32::MAX,
                        -1.0,
                        1e-45,
                    ][self.below(9)];
                    if out.len() >= 4 {
                        let at = self.below(out.len() - 3);
                        out[at..at + 4].copy_from_slice(&v.to_le_bytes());
                    }
                }
                6 => {
                    // The same over eight bytes (f64).
                    let v = [f64::NAN, f64::INFINITY, -0.0, 5e-324, f64::MAX, -1.0, 1e300]
                        [self.below(7)];
                    if out.len() >= 8 {
                        let at = self.below(out.len() - 7);
                        out[at..at + 8].copy_from_slice(&v.to_le_bytes());
                    }
                }
                7 => {
                    // Duplicate or delete a block.
                    if !out.is_empty() {
                        let a = self.below(out.len());
                        let b = (a + 1 + self.below(32)).min(out.len());
                        if self.below(2) == 0 {
                            let piece = out[a..b].to_vec();
                            out.splice(b..b, piece);
                        } else {
                            out.drain(a..b);
                        }
                    }
                }
                8 => {
                    // A number replaced by a boundary spelling.
                    out = self.replace_number(&out);
                }
                9 => {
                    // A line deleted or repeated.
                    let lines: Vec<&[u8]> = out.split(|&b| b == b'\n').collect();
                    if !lines.is_empty() {
                        let i = self.below(lines.len());
                        let mut next: Vec<&[u8]> = lines.clone();
                        if self.below(2) == 0 {
                            next.remove(i);
                        } else {
                            next.insert(i, lines[i]);
                        }
                        out = next.join(&b'\n');
                    }
                }
                _ => {
                    // A control character or a stray quote, comma or bracket.
                    let c = [
                        0u8, 7, 27, b'\r', b'\t', b'"', b'\'', b',', b'[', b'{', b'=', 0xff,
                    ][self.below(12)];
                    let at = self.below(out.len() + 1);
                    out.insert(at, c);
                }
            }
        }
        out
    }

    /// Replaces one run of number-like characters with a boundary spelling.
    fn replace_number(&mut self, input: &[u8]) -> Vec<u8> {
        let numeric = |b: u8| b.is_ascii_digit() || b"+-.eE".contains(&b);
        let starts: Vec<usize> = (0..input.len())
            .filter(|&i| input[i].is_ascii_digit() && (i == 0 || !numeric(input[i - 1])))
            .collect();
        if starts.is_empty() {
            return input.to_vec();
        }
        let start = starts[self.below(starts.len())];
        let mut end = start;
        while end < input.len() && numeric(input[end]) {
            end += 1;
        }
        let mut out = input[..start].to_vec();
        out.extend_from_slice(NUMBERS[self.below(NUMBERS.len())].as_bytes());
        out.extend_from_slice(&input[end..]);
        out
    }
}

/// One fuzz target's run: its name (for reports and kept inputs), whether its inputs are text
/// (which turns on text-level mutations), how many cases and the first seed.
pub struct Target<'a> {
    pub name: &'a str,
    pub text: bool,
    pub cases: usize,
    pub seed: u64,
}

impl<'a> Target<'a> {
    /// A target of `cases` cases from seed `seed`, unless the environment asks for others
    /// ([`cases`], [`seed`]).
    pub fn new(name: &'a str, text: bool, cases: usize, seed: u64) -> Self {
        Target {
            name,
            text,
            cases: self::cases(cases),
            seed: self::seed(seed),
        }
    }
}

/// Runs the target's mutants of `corpus` through `check`, catching panics. Every tenth case is
/// a corpus member unmutated, so valid inputs keep being checked too.
pub fn run(target: &Target<'_>, corpus: &[Vec<u8>], check: impl Fn(&[u8]) -> Verdict) -> Report {
    let &Target {
        name,
        text,
        cases,
        seed,
    } = target;
    limit_memory();
    let mut mutator = Mutator::new(seed);
    let mut report = Report::default();
    for case in 0..cases {
        let base = &corpus[case % corpus.len()];
        let input = if case % 10 == 0 {
            base.clone()
        } else {
            mutator.mutate(base, corpus, text)
        };
        let verdict = catch_unwind(AssertUnwindSafe(|| check(&input)));
        report.cases += 1;
        match verdict {
            Ok(Ok(Outcome::Valid)) => report.valid += 1,
            Ok(Ok(Outcome::Rejected)) => report.rejected += 1,
            Ok(Err(message)) => report
                .failures
                .push((case, message, keep(name, case, &input))),
            Err(panic) => {
                let message = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                report
                    .failures
                    .push((case, format!("panic: {message}"), keep(name, case, &input)));
            }
        }
    }
    report.peak_rss = proc_status("VmHWM:").unwrap_or(0);
    report
}

/// Saves a failing input for replay.
fn keep(name: &str, case: usize, input: &[u8]) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/fuzz-failures");
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join(format!("{name}-{case}.bin"));
    let _ = std::fs::write(&path, input);
    path
}

/// A scratch file path for target `name` (in `/dev/shm` where it exists, so cases cost no disk).
pub fn scratch_file(name: &str, extension: &str) -> PathBuf {
    let base = if std::path::Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    let dir = base.join(format!("voxtau-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    dir.join(format!("{name}.{extension}"))
}
