//! `decode_packet`: one binary v1 packet (docs/formats.md section 2) from
//! its COBS segment, for `magrs.hardware.protocol.decode_packet`; `cobs_decode`;
//! `counts_to_uT` (the packet's counts in microtesla, saturation and status counts);
//! `BinaryStream` (the stream decoder, converting in the same call).

use numpy::ndarray::{Array1, Array2, ArrayView2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods, ToPyArray};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyFloat, PyList};

use super::step::c_order;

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

/// Full-scale range of [`BinaryStream::feed`]: one value, or one per component of
/// an (n, 3) array, which applies to packets of n sensors only (others: saturated
/// at ±32767 counts alone, as `magrs.hardware.protocol.range_for`).
enum StreamRange {
    Scalar(f64),
    Axes(Vec<f64>),
}

impl StreamRange {
    fn of(ob: &Bound<'_, PyAny>) -> PyResult<Self> {
        if let Ok(f) = ob.downcast::<PyFloat>() {
            return Ok(StreamRange::Scalar(f.value()));
        }
        if let Ok(a) = ob.downcast::<PyArray2<f64>>() {
            if a.shape()[1] == 3 {
                let v = c_order(a).ok_or_else(|| PyTypeError::new_err("range_uT: a misaligned array"))?;
                return Ok(StreamRange::Axes(v));
            }
        }
        // any other real number (an int, a NumPy scalar, a 0-d array) is a float to the caller
        if ob.downcast::<PyUntypedArray>().map_or(true, |a| a.ndim() == 0) {
            if let Ok(v) = ob.extract::<f64>() {
                return Ok(StreamRange::Scalar(v));
            }
        }
        Err(PyTypeError::new_err(
            "range_uT: expected a float or a float64 (N, 3) array",
        ))
    }

    fn for_sensors(&self, n: usize) -> &[f64] {
        match self {
            StreamRange::Scalar(r) => std::slice::from_ref(r),
            StreamRange::Axes(v) if v.len() == 3 * n => v,
            StreamRange::Axes(_) => &[f64::INFINITY],
        }
    }
}

/// A packet converted: `(seq, t_us, lsb_uT, counts (n, 3) int16, status (n,) uint8,
/// B (n, 3) uT, saturated (n, 3), sensors skipped, not ready, saturated)`.
type StreamFrame<'py> = (
    u32,
    u32,
    f64,
    Bound<'py, PyArray2<i16>>,
    Bound<'py, PyArray1<u8>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<bool>>,
    usize,
    usize,
    usize,
);

fn counts_array<'py>(py: Python<'py>, p: &wire::Packet) -> Bound<'py, PyArray2<i16>> {
    let n = p.status.len();
    match ArrayView2::from_shape((n, 3), &p.counts) {
        Ok(v) => v.to_pyarray(py),
        Err(_) => Array2::<i16>::zeros((n, 3)).to_pyarray(py),
    }
}

fn converted<'py>(py: Python<'py>, p: wire::Packet, range: &StreamRange) -> StreamFrame<'py> {
    let n = p.status.len();
    let c: Vec<f64> = p.counts.iter().map(|&v| v as f64).collect();
    let (mut b, mut sat) = (Vec::with_capacity(3 * n), Vec::with_capacity(3 * n));
    let s = wire::counts_to_ut(&c, true, &p.status, p.lsb_uT, range.for_sensors(n), &mut b, &mut sat);
    let b = ArrayView2::from_shape((n, 3), &b).map(|v| v.to_pyarray(py));
    let sat = ArrayView2::from_shape((n, 3), &sat).map(|v| v.to_pyarray(py));
    let (b, sat) = match (b, sat) {
        (Ok(b), Ok(sat)) => (b, sat),
        _ => (
            Array2::<f64>::zeros((n, 3)).to_pyarray(py),
            Array2::from_elem((n, 3), false).to_pyarray(py),
        ),
    };
    let counts = counts_array(py, &p);
    let status = PyArray1::from_slice(py, &p.status);
    (
        p.seq,
        p.t_us,
        p.lsb_uT,
        counts,
        status,
        b,
        sat,
        s.skipped,
        s.not_ready,
        s.saturated,
    )
}

/// The binary v1 stream decoder of `magrs.hardware.protocol.BinaryDecoder`
/// (bounded buffer, sync discards, the fault counts), with the conversion of
/// each packet to microtesla in the same call when a range is given: the
/// live path's one core call per read.
#[pyclass(module = "magrs._core")]
pub(super) struct BinaryStream {
    inner: wire::BinaryStream,
}

#[pymethods]
impl BinaryStream {
    #[new]
    #[pyo3(signature = (max_segment))]
    fn new(max_segment: usize) -> Self {
        BinaryStream {
            inner: wire::BinaryStream::new(max_segment),
        }
    }

    /// Consume bytes: `(packets, sync_discards, crc_failures, framing_errors)`.
    /// Without `range_uT` each packet is `(seq, t_us, lsb_uT, counts, status)`;
    /// with it (a float, or a float64 (N, 3) array) also `B, saturated, skipped,
    /// not_ready, saturated sensors` as `counts_to_uT` gives them.
    #[pyo3(signature = (data, range_uT=None))]
    fn feed<'py>(
        &mut self,
        py: Python<'py>,
        data: &[u8],
        range_uT: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<(Bound<'py, PyList>, usize, usize, usize)> {
        let range = range_uT.map(StreamRange::of).transpose()?;
        let out = PyList::empty(py);
        let mut err: Option<PyErr> = None;
        let f = self.inner.feed(data, |p| {
            let r = match &range {
                Some(range) => out.append(converted(py, p, range)),
                None => {
                    let counts = counts_array(py, &p);
                    let status = PyArray1::from_slice(py, &p.status);
                    out.append((p.seq, p.t_us, p.lsb_uT, counts, status))
                }
            };
            if let Err(e) = r {
                err.get_or_insert(e);
            }
        });
        if let Some(e) = err {
            return Err(e);
        }
        Ok((out, f.sync_discards, f.crc_failures, f.framing_errors))
    }

    /// Forget any partial segment (after a reconnect).
    fn resync(&mut self) {
        self.inner.resync();
    }

    fn __getnewargs__(&self) -> (usize,) {
        (self.inner.max_segment,)
    }

    /// `(partial segment, skipping a runaway, next failure a sync discard, locked)`:
    /// a decoder pickles and copies with its stream.
    fn __getstate__<'py>(&self, py: Python<'py>) -> (Bound<'py, PyBytes>, bool, bool, bool) {
        let (buf, discarding, lenient) = self.inner.state();
        (PyBytes::new(py, buf), discarding, lenient, self.inner.locked)
    }

    fn __setstate__(&mut self, state: (Vec<u8>, bool, bool, bool)) {
        let (buf, discarding, lenient, locked) = state;
        self.inner.restore(&buf, discarding, lenient);
        self.inner.locked = locked;
    }

    /// A packet has been decoded.
    #[getter]
    fn locked(&self) -> bool {
        self.inner.locked
    }

    /// Bytes of a partial segment held.
    #[getter]
    fn buffered(&self) -> usize {
        self.inner.buffered()
    }

    /// Longest run without `0x00` kept (bytes); settable, applies from the next byte fed.
    #[getter]
    fn max_segment(&self) -> usize {
        self.inner.max_segment
    }

    #[setter]
    fn set_max_segment(&mut self, max_segment: usize) {
        self.inner.max_segment = max_segment;
    }
}
