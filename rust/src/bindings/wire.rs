//! `decode_packet`: one binary v1 packet (docs/formats.md section 2) from
//! its COBS segment, for `magrs.hardware.protocol.decode_packet`; `cobs_decode`;
//! `counts_to_uT` (the packet's counts in microtesla, saturation and status counts).

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::error::Error;
use crate::wire::{self, WireError};

/// A packet's fields, or why the segment is not one.
#[derive(IntoPyObject)]
pub(super) enum Decoded<'py> {
    /// `(seq, t_us, lsb_uT, counts (n, 3) int16, status (n,) uint8)`.
    Packet((u32, u32, f64, Bound<'py, PyArray2<i16>>, Bound<'py, PyArray1<u8>>)),
    /// `(kind, message)`: kind `"framing"` or `"crc"`.
    Fault((&'static str, String)),
}

/// Decode one COBS segment (without its `0x00`): the packet's fields, or
/// `(kind, message)` (bad data is the normal case of a noisy line, not an
/// exception).
#[pyfunction]
pub(super) fn decode_packet<'py>(py: Python<'py>, segment: &[u8]) -> Decoded<'py> {
    let mut scratch = Vec::with_capacity(segment.len());
    match wire::decode_packet(segment, &mut scratch) {
        Ok(p) => {
            let n = p.status.len();
            let counts = Array2::from_shape_vec((n, 3), p.counts).unwrap_or_else(|_| Array2::zeros((n, 3)));
            Decoded::Packet((
                p.seq,
                p.t_us,
                p.lsb_uT,
                counts.into_pyarray(py),
                Array1::from_vec(p.status).into_pyarray(py),
            ))
        }
        Err(WireError::Crc) => Decoded::Fault(("crc", "packet: CRC mismatch".into())),
        Err(WireError::Framing(m)) => Decoded::Fault(("framing", m)),
    }
}

/// COBS-decode one segment: `(decoded bytes, None)` or `(None, message)`.
#[pyfunction]
pub(super) fn cobs_decode<'py>(py: Python<'py>, segment: &[u8]) -> (Option<Bound<'py, PyBytes>>, Option<String>) {
    let mut out = Vec::with_capacity(segment.len());
    match wire::cobs_decode(segment, &mut out) {
        Ok(()) => (Some(PyBytes::new(py, &out)), None),
        Err(m) => (None, Some(m)),
    }
}

/// Counts of a packet: the wire's int16, or float64 (text lines). Read by
/// copy (a per-frame call: no borrow bookkeeping of the arrays).
#[derive(FromPyObject)]
pub(super) enum CountsArg<'py> {
    I16(Bound<'py, PyArray2<i16>>),
    F64(Bound<'py, PyArray2<f64>>),
}

/// One per component (N, 3), or one full-scale range. The array is tried
/// first: a failed float conversion of an array costs NumPy an exception
/// (several microseconds per frame), a failed array downcast of a float does not.
#[derive(FromPyObject)]
pub(super) enum RangeArg<'py> {
    Axes(Bound<'py, PyArray2<f64>>),
    Scalar(f64),
}

/// `(B (n, 3) uT, saturated (n, 3), sensors skipped, not ready, saturated)`.
type Converted<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<bool>>,
    usize,
    usize,
    usize,
);

/// Counts (n, 3) to microtesla by the rules of `magrs.hardware.protocol.counts_to_uT`
/// (`integer`: the counts are integers, so ±32767 is clipped), with the
/// per-sensor status summary.
#[pyfunction]
#[pyo3(signature = (counts, status, lsb_uT, range_uT, *, integer))]
pub(super) fn counts_to_uT<'py>(
    py: Python<'py>,
    counts: CountsArg<'py>,
    status: Bound<'py, PyArray1<u8>>,
    lsb_uT: f64,
    range_uT: RangeArg<'py>,
    integer: bool,
) -> PyResult<Converted<'py>> {
    let (c, shape): (Vec<f64>, _) = match &counts {
        CountsArg::I16(a) => (
            a.to_owned_array().iter().map(|&v| v as f64).collect(),
            (a.shape()[0], a.shape()[1]),
        ),
        CountsArg::F64(a) => (
            a.to_owned_array().iter().copied().collect(),
            (a.shape()[0], a.shape()[1]),
        ),
    };
    let status: Vec<u8> = status.to_owned_array().to_vec();
    let range: Vec<f64> = match &range_uT {
        RangeArg::Scalar(r) => vec![*r],
        RangeArg::Axes(a) => a.to_owned_array().iter().copied().collect(),
    };
    let n = shape.0;
    let range_ok = match &range_uT {
        RangeArg::Scalar(_) => true,
        RangeArg::Axes(a) => a.shape() == [n, 3],
    };
    if shape.1 != 3 || status.len() != n || !range_ok {
        return Err(Error::Shape {
            arg: "counts",
            expected: format!("counts (n, 3), status (n,), range_uT a float or (n, 3); n = {n}"),
            got: format!("{shape:?}, {} statuses, {} ranges", status.len(), range.len()),
        }
        .into());
    }
    let (mut b, mut sat) = (Vec::with_capacity(3 * n), Vec::with_capacity(3 * n));
    let s = wire::counts_to_ut(&c, integer, &status, lsb_uT, &range, &mut b, &mut sat);
    let b = Array2::from_shape_vec((n, 3), b).unwrap_or_else(|_| Array2::zeros((n, 3)));
    let sat = Array2::from_shape_vec((n, 3), sat).unwrap_or_else(|_| Array2::from_elem((n, 3), false));
    Ok((
        b.into_pyarray(py),
        sat.into_pyarray(py),
        s.skipped,
        s.not_ready,
        s.saturated,
    ))
}
