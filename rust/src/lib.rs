//! magrs core: magnet field kernels, a Levenberg–Marquardt solver and
//! localisation of a permanent magnet from a magnetometer array.
//!
//! Units everywhere: millimetres, microtesla, seconds. A dipole strength `k`
//! is in uT·mm³ (`k = 1e8 · m[A·m²]`, since mu0/4pi = 1e-7 T·m/A), so that the
//! field is `B = k (3 (u·r̂) r̂ − u) / r³` with `r` in mm.
//!
//! The crate is Python-free; the `python` feature adds the pyo3 bindings.

pub mod calibrate;
pub mod effects;
pub mod error;
pub mod exact;

pub use error::{Error, Result};
pub mod fields;
pub mod localize;
pub mod lut;
pub mod solver;

#[cfg(feature = "python")]
mod bindings;
