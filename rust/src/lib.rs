//! magrs core: magnet field kernels, a Levenberg–Marquardt solver and
//! localisation of a permanent magnet from a magnetometer array.
//!
//! Units everywhere: millimetres, microtesla, seconds. A dipole strength `k`
//! is in uT·mm³ (`k = 1e8 · m[A·m²]`, since mu0/4pi = 1e-7 T·m/A), so that the
//! field is `B = k (3 (u·r̂) r̂ − u) / r³` with `r` in mm.
//!
//! Layers, bottom to top; a module uses only the layers below it (checked by
//! `tests/layering.rs`):
//!
//! 1. [`error`]: the one error type;
//! 2. [`geometry`]: pose state, tangent basis, retraction, rotations, slerp;
//! 3. [`physics`]: field kernels, the effects catalogue, the forward model;
//! 4. [`solve`]: the generic LM, localisation, calibration;
//! 5. [`lut`]: lookup-table compensation of pose estimates;
//! 6. [`wire`]: the binary serial protocol's packet decoding (COBS, CRC);
//! 7. `bindings`: the Python module `magrs._core`, compiled only with the
//!    `python` feature (the rest of the crate is Python-free).

pub mod error;
pub mod geometry;
pub mod lut;
pub mod physics;
pub mod solve;
pub mod wire;

pub use error::{Error, Result};

#[cfg(feature = "python")]
mod bindings;
