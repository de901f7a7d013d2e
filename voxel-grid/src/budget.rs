//! The memory budget: every allocation whose size comes from input is checked against it first.
//!
//! A resolution, an image size, a batch size or a file header can ask for any number of bytes; a
//! request beyond what the machine has would abort the process (Rust's allocator does not return
//! errors). So code that is about to make such an allocation calls [`check`] with what it is for
//! and the bytes it will need, and gets a [`MemoryError`] — a one-line error naming the use, the
//! bytes and the limit — instead of an abort.
//!
//! The limit is process-wide: `VOXTAU_MEMORY_LIMIT` (bytes, or with a `K`, `M`, `G` or `T` suffix,
//! powers of 1024) when set, otherwise three quarters of the machine's physical memory
//! (`/proc/meminfo`; 8 GiB where that cannot be read). [`set_limit`] changes it for the rest of the
//! process (tests use it).

use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

/// An allocation that the budget refused. It is the input's doing: the size came from it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{what} would need {} of memory, more than the limit of {} (set VOXTAU_MEMORY_LIMIT to change it)",
    human_bytes(*bytes as u128),
    human_bytes(*limit as u128)
)]
pub struct MemoryError {
    /// What the memory was for, e.g. "the rays of a 4096x4096 render at 16x16 samples".
    pub what: String,
    /// Bytes it would need (saturated at `u64::MAX`).
    pub bytes: u64,
    /// The limit it exceeds, bytes.
    pub limit: u64,
}

/// `VOXTAU_MEMORY_LIMIT` is set to something that is not a size in bytes. It is the user's doing.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "VOXTAU_MEMORY_LIMIT={value:?} is not a size in bytes (a number, optionally with K, M, G or T: powers of 1024)"
)]
pub struct LimitVariableError {
    /// The variable's value, as set.
    pub value: String,
}

/// Checks `VOXTAU_MEMORY_LIMIT`: unset, or a size [`parse_bytes`] reads. A program calls it
/// before its first allocation, so a limit it cannot read is refused rather than silently
/// replaced by the default.
pub fn check_limit_variable() -> Result<(), LimitVariableError> {
    match std::env::var_os("VOXTAU_MEMORY_LIMIT") {
        None => Ok(()),
        Some(value) => match value.to_str().and_then(parse_bytes) {
            Some(_) => Ok(()),
            None => Err(LimitVariableError {
                value: value.to_string_lossy().into_owned(),
            }),
        },
    }
}

/// `0` means "not read yet"; the limit itself is never 0.
static LIMIT: AtomicU64 = AtomicU64::new(0);

/// The current limit, bytes.
pub fn limit() -> u64 {
    static DEFAULT: OnceLock<u64> = OnceLock::new();
    match LIMIT.load(Ordering::Relaxed) {
        0 => *DEFAULT.get_or_init(default_limit),
        set => set,
    }
}

/// Sets the limit for the rest of the process (at least 1 byte).
pub fn set_limit(bytes: u64) {
    LIMIT.store(bytes.max(1), Ordering::Relaxed);
}

/// Refuses an allocation of `bytes` for `what` when it exceeds the limit.
pub fn check(what: impl Into<String>, bytes: u128) -> Result<(), MemoryError> {
    let limit = limit();
    if bytes > limit as u128 {
        return Err(MemoryError {
            what: what.into(),
            bytes: bytes.min(u64::MAX as u128) as u64,
            limit,
        });
    }
    Ok(())
}

/// `count` items of `T`, checked: the bytes as u128 (no overflow), or the error.
pub fn check_items<T>(what: impl Into<String>, count: u128) -> Result<(), MemoryError> {
    check(what, count.saturating_mul(std::mem::size_of::<T>() as u128))
}

/// `VOXTAU_MEMORY_LIMIT`, else three quarters of physical memory, else 8 GiB.
fn default_limit() -> u64 {
    if let Some(bytes) = std::env::var("VOXTAU_MEMORY_LIMIT")
        .ok()
        .and_then(|v| parse_bytes(&v))
    {
        return bytes.max(1);
    }
    physical_memory().map_or(8 << 30, |total| total / 4 * 3)
}

/// Physical memory from `/proc/meminfo` (`MemTotal: N kB`).
fn physical_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// Why a text is not a size in bytes ([`parse_size`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SizeError {
    /// Not a number ≥ 0 with an optional suffix.
    NotASize,
    /// A size, but not below 2⁶⁴ bytes.
    TooLarge,
}

/// `123`, `64K`, `1.5G` (powers of 1024) as bytes.
pub fn parse_size(text: &str) -> Result<u64, SizeError> {
    let text = text.trim();
    let (number, scale) = match text.char_indices().last().ok_or(SizeError::NotASize)? {
        (i, 'k' | 'K') => (&text[..i], 1u64 << 10),
        (i, 'm' | 'M') => (&text[..i], 1 << 20),
        (i, 'g' | 'G') => (&text[..i], 1 << 30),
        (i, 't' | 'T') => (&text[..i], 1 << 40),
        _ => (text, 1),
    };
    let value: f64 = number.trim().parse().map_err(|_| SizeError::NotASize)?;
    if value.is_nan() || value < 0.0 {
        return Err(SizeError::NotASize);
    }
    let bytes = value * scale as f64;
    if bytes >= u64::MAX as f64 {
        return Err(SizeError::TooLarge);
    }
    Ok(bytes as u64)
}

/// [`parse_size`], without the reason.
pub fn parse_bytes(text: &str) -> Option<u64> {
    parse_size(text).ok()
}

/// `1536` → `1.5 KiB`; whole bytes below 1 KiB.
pub fn human_bytes(bytes: u128) -> String {
    const UNITS: [&str; 6] = ["KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    if bytes < 1024 {
        return format!("{bytes} bytes");
    }
    let mut value = bytes as f64 / 1024.0;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    format!("{value:.1} {}", UNITS[unit])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_and_print() {
        assert_eq!(parse_bytes("123"), Some(123));
        assert_eq!(parse_bytes("64K"), Some(64 << 10));
        assert_eq!(parse_bytes("1.5g"), Some(3 << 29));
        assert_eq!(parse_bytes(" 2 T "), Some(2 << 40));
        assert_eq!(parse_bytes("-1"), None);
        assert_eq!(parse_bytes("lots"), None);
        assert_eq!(parse_bytes("1e30G"), None);
        assert_eq!(human_bytes(512), "512 bytes");
        assert_eq!(human_bytes(3 << 29), "1.5 GiB");
        assert_eq!(human_bytes(240 << 30), "240.0 GiB");
    }

    #[test]
    fn the_check_refuses_what_exceeds_the_limit() {
        let limit = limit();
        assert!(check("x", limit as u128).is_ok());
        let e = check("the rays", limit as u128 + 1).unwrap_err();
        assert_eq!((e.bytes, e.limit), (limit + 1, limit));
        assert!(e.to_string().starts_with("the rays would need"), "{e}");
        assert!(check_items::<f64>("x", u128::MAX).is_err());
    }
}
