//! The one error type of the core. The Python bindings map every variant to
//! `magrs.MagrsError` (a `ValueError`), see `bindings/mod.rs`.

use thiserror::Error;

/// Everything that can go wrong in the core, with the argument it concerns.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum Error {
    /// An argument has the wrong shape.
    #[error("{arg}: expected shape {expected}, got {got}")]
    Shape {
        arg: &'static str,
        expected: String,
        got: String,
    },
    /// An argument holds NaN or infinity where finite numbers are required.
    #[error("{arg}: {what} must be finite (found a non-finite value at index {index})")]
    NonFinite {
        arg: &'static str,
        what: &'static str,
        index: usize,
    },
    /// An argument is empty where at least one element is needed.
    #[error("{arg}: must not be empty")]
    Empty { arg: &'static str },
    /// A value is outside its valid range.
    #[error("{arg}: {message}")]
    Invalid { arg: &'static str, message: String },
    /// Fewer finite readings than unknowns in a frame.
    #[error("readings: frame {frame} has {finite} finite readings, fewer than the {unknowns} unknowns")]
    TooFewReadings {
        frame: usize,
        finite: usize,
        unknowns: usize,
    },
    /// A field point lies inside (or on the surface of) a magnet body.
    #[error("sensor at ({:.3}, {:.3}, {:.3}) mm lies inside the magnet", point_mm[0], point_mm[1], point_mm[2])]
    InsideMagnet { point_mm: [f64; 3] },
}

/// Result alias of the core.
pub type Result<T> = std::result::Result<T, Error>;
