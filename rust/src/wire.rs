//! The binary wire protocol v1 of docs/formats.md section 2, decoding side:
//! COBS, CRC-16/CCITT-FALSE and the packet layout (the hot path of live
//! tracking; `magrs.hardware.protocol` keeps the stream handling, counters
//! and encoding). Packet, little-endian: `"MG"`, version u8 (1), n_sensors
//! u8, seq u32, t_us u32, lsb_uT f32, counts i16 (n, 3), status u8 (n),
//! CRC-16 u16 of everything before it: `18 + 7 n` bytes.

/// First two bytes of every packet.
pub const MAGIC: [u8; 2] = *b"MG";
/// The protocol version decoded here.
pub const VERSION: u8 = 1;
/// Header bytes (magic, version, n_sensors, seq, t_us, lsb_uT).
pub const HEADER: usize = 16;

/// Decoded size of a packet of `n` sensors.
pub const fn packet_size(n: usize) -> usize {
    HEADER + 7 * n + 2
}

/// Why a segment is not a packet: `Framing` (bad COBS, length, magic or
/// version, with the reason) or `Crc` (checked last).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireError {
    Framing(String),
    Crc,
}

/// One decoded packet.
#[derive(Debug, Clone, PartialEq)]
pub struct Packet {
    pub seq: u32,
    pub t_us: u32,
    /// Microtesla per count (the wire's f32, widened).
    pub lsb_uT: f64,
    /// Counts, sensor-major `(n, 3)`.
    pub counts: Vec<i16>,
    /// Status byte per sensor.
    pub status: Vec<u8>,
}

/// COBS-decode `data` (one segment, without its `0x00`) into `out`.
///
/// Errors name the offset: a zero code byte, a code byte pointing past the
/// end, or a zero byte inside a block.
pub fn cobs_decode(data: &[u8], out: &mut Vec<u8>) -> Result<(), String> {
    out.clear();
    let n = data.len();
    let mut i = 0;
    while i < n {
        let c = data[i] as usize;
        if c == 0 {
            return Err(format!("COBS: zero code byte at offset {i}"));
        }
        let j = i + c;
        if j > n {
            return Err(format!(
                "COBS: code byte {c} at offset {i} points past the end ({n} bytes)"
            ));
        }
        let block = &data[i + 1..j];
        if block.contains(&0) {
            return Err(format!("COBS: zero byte inside the block at offset {i}"));
        }
        out.extend_from_slice(block);
        i = j;
        if c < 0xFF && i < n {
            out.push(0);
        }
    }
    Ok(())
}

/// CRC-16/CCITT-FALSE: polynomial 0x1021, initial 0xFFFF, no reflection,
/// no final XOR (check value `0x29B1` for `b"123456789"`).
pub fn crc16_ccitt_false(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

fn u32_at(p: &[u8], i: usize) -> u32 {
    u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]])
}

/// Decode one COBS segment (without its `0x00`) into a [`Packet`]; the
/// checks in order: COBS, minimum length, magic, version, length for the
/// packet's `n_sensors`, CRC. `scratch` holds the decoded bytes.
pub fn decode_packet(segment: &[u8], scratch: &mut Vec<u8>) -> Result<Packet, WireError> {
    cobs_decode(segment, scratch).map_err(WireError::Framing)?;
    let p = &scratch[..];
    let framing = |m: String| Err(WireError::Framing(m));
    if p.len() < HEADER + 2 {
        return framing(format!(
            "packet: {} bytes, shorter than the {}-byte minimum",
            p.len(),
            HEADER + 2
        ));
    }
    if p[..2] != MAGIC {
        return framing(format!("packet: bad magic {} (expected b'MG')", py_bytes(&p[..2])));
    }
    if p[2] != VERSION {
        return framing(format!(
            "packet: unknown version {} (this reader speaks {VERSION})",
            p[2]
        ));
    }
    let n = p[3] as usize;
    if n == 0 || p.len() != packet_size(n) {
        return framing(format!(
            "packet: {} bytes for n_sensors={n}, expected {}",
            p.len(),
            packet_size(n)
        ));
    }
    let body = p.len() - 2;
    if crc16_ccitt_false(&p[..body]) != u16::from_le_bytes([p[body], p[body + 1]]) {
        return Err(WireError::Crc);
    }
    let counts = p[HEADER..HEADER + 6 * n]
        .chunks_exact(2)
        .map(|c| i16::from_le_bytes([c[0], c[1]]))
        .collect();
    Ok(Packet {
        seq: u32_at(p, 4),
        t_us: u32_at(p, 8),
        lsb_uT: f32::from_le_bytes([p[12], p[13], p[14], p[15]]) as f64,
        counts,
        status: p[HEADER + 6 * n..body].to_vec(),
    })
}

/// Status bit 0: the sensor had fresh data.
pub const STATUS_READY: u8 = 0x01;
/// Status bit 1: a component overflowed (the device cannot say which).
pub const STATUS_OVERFLOW: u8 = 0x02;
/// Status bit 2: the sensor was not read (its reading is missing).
pub const STATUS_SKIPPED: u8 = 0x04;
/// The counts of a clipped component (±).
pub const COUNT_LIMIT: f64 = 32767.0;

/// What [`counts_to_ut`] found, per sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StatusSummary {
    /// Sensors with the skipped bit.
    pub skipped: usize,
    /// Sensors with neither the ready nor the skipped bit.
    pub not_ready: usize,
    /// Sensors (not skipped) with a saturated component.
    pub saturated: usize,
}

/// Convert one packet's counts (sensor-major, `3 n`) to microtesla, in
/// place of `b_ut` and `sat` (resized), by the rules of docs/serial.md:
/// `B = counts · lsb`; a component at or beyond `±range` (a hair under it,
/// for the f32 LSB) or, for integer counts, at ±32767 is saturated and
/// stored as `±range` by its sign; a sensor with the overflow bit and no
/// such component has all three saturated; a skipped sensor is NaN (and
/// not saturated). `range_ut`: one value, or one per component.
pub fn counts_to_ut(
    counts: &[f64],
    integer: bool,
    status: &[u8],
    lsb_ut: f64,
    range_ut: &[f64],
    b_ut: &mut Vec<f64>,
    sat: &mut Vec<bool>,
) -> StatusSummary {
    let m = counts.len();
    b_ut.clear();
    sat.clear();
    let range = |k: usize| if range_ut.len() == m { range_ut[k] } else { range_ut[0] };
    for (k, &c) in counts.iter().enumerate() {
        let b = c * lsb_ut;
        let s = b.abs() >= range(k) * (1.0 - 1e-6) || (integer && c.abs() >= COUNT_LIMIT);
        b_ut.push(b);
        sat.push(s);
    }
    let mut summary = StatusSummary::default();
    for (i, &st) in status.iter().enumerate().take(m / 3) {
        let ix = 3 * i..3 * i + 3;
        if st & STATUS_OVERFLOW != 0 && !sat[ix.clone()].iter().any(|&s| s) {
            sat[ix.clone()].fill(true);
        }
        for k in ix.clone() {
            if sat[k] {
                b_ut[k] = if b_ut[k] < 0.0 { -range(k) } else { range(k) };
            }
        }
        if st & STATUS_SKIPPED != 0 {
            b_ut[ix.clone()].fill(f64::NAN);
            sat[ix.clone()].fill(false);
            summary.skipped += 1;
        } else if st & STATUS_READY == 0 {
            summary.not_ready += 1;
        }
        summary.saturated += sat[ix].iter().any(|&s| s) as usize;
    }
    summary
}

/// What a stream of bytes held, segment by segment, since the last call of
/// [`BinaryStream::feed`]: the failures counted the way `magrs.hardware.Counters`
/// does (the first failing segment after opening or [`BinaryStream::resync`]
/// is a sync discard: a stream joined mid-packet).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamFaults {
    pub sync_discards: usize,
    pub crc_failures: usize,
    pub framing_errors: usize,
}

/// The binary v1 stream decoder: splits bytes at `0x00` into COBS segments
/// with a bounded buffer (a run longer than `max_segment` bytes is one framing
/// error, skipped up to the next `0x00`) and decodes each (empty segments,
/// from consecutive delimiters, are skipped).
#[derive(Debug, Clone)]
pub struct BinaryStream {
    buf: Vec<u8>,
    scratch: Vec<u8>,
    discarding: bool,
    lenient: bool,
    /// A packet has been decoded (protocol auto-detection uses it).
    pub locked: bool,
    pub max_segment: usize,
}

impl BinaryStream {
    pub fn new(max_segment: usize) -> Self {
        BinaryStream {
            buf: Vec::new(),
            scratch: Vec::new(),
            discarding: false,
            lenient: true,
            locked: false,
            max_segment,
        }
    }

    /// Bytes of a partial segment held.
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// What the stream holds between calls: the partial segment, whether a runaway
    /// is being skipped, whether the next failure is a sync discard (for pickling).
    pub fn state(&self) -> (&[u8], bool, bool) {
        (&self.buf, self.discarding, self.lenient)
    }

    /// The stream as [`BinaryStream::state`] described it.
    pub fn restore(&mut self, buf: &[u8], discarding: bool, lenient: bool) {
        self.buf.clear();
        self.buf.extend_from_slice(buf);
        self.discarding = discarding;
        self.lenient = lenient;
    }

    /// Forget any partial segment: the next one may be joined mid-way.
    pub fn resync(&mut self) {
        self.buf.clear();
        self.discarding = false;
        self.lenient = true;
    }

    fn fail(&mut self, crc: bool, faults: &mut StreamFaults) {
        if self.lenient {
            faults.sync_discards += 1;
        } else if crc {
            faults.crc_failures += 1;
        } else {
            faults.framing_errors += 1;
        }
        self.lenient = false;
    }

    fn segment(&mut self, faults: &mut StreamFaults, on_packet: &mut impl FnMut(Packet)) {
        if self.buf.is_empty() {
            return;
        }
        match decode_packet(&self.buf, &mut self.scratch) {
            Ok(p) => {
                self.lenient = false;
                self.locked = true;
                on_packet(p);
            }
            Err(e) => self.fail(e == WireError::Crc, faults),
        }
        self.buf.clear();
    }

    /// Consume `data`: each packet it completes goes to `on_packet`, in order;
    /// the segments that are not packets are counted in the returned faults.
    pub fn feed(&mut self, data: &[u8], mut on_packet: impl FnMut(Packet)) -> StreamFaults {
        let mut faults = StreamFaults::default();
        let mut rest = data;
        loop {
            let z = rest.iter().position(|&b| b == 0);
            let run = &rest[..z.unwrap_or(rest.len())];
            if !self.discarding {
                self.buf.extend_from_slice(run);
                if self.buf.len() > self.max_segment {
                    self.fail(false, &mut faults); // runaway: one framing error, skip to the next 0x00
                    self.buf.clear();
                    self.discarding = true;
                }
            }
            let Some(z) = z else { break };
            if self.discarding {
                self.discarding = false;
            } else {
                self.segment(&mut faults, &mut on_packet);
            }
            rest = &rest[z + 1..];
        }
        faults
    }
}

/// `bytes` as Python writes it (`b'MX'`, `b'\x00\xff'`), for the messages.
fn py_bytes(b: &[u8]) -> String {
    let mut s = String::from("b'");
    for &c in b {
        match c {
            b'\\' => s.push_str("\\\\"),
            b'\'' => s.push_str("\\'"),
            0x20..=0x7E => s.push(c as char),
            b'\t' => s.push_str("\\t"),
            b'\n' => s.push_str("\\n"),
            b'\r' => s.push_str("\\r"),
            _ => s.push_str(&format!("\\x{c:02x}")),
        }
    }
    s.push('\'');
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// COBS encoding, written independently of the decoder (the reference of the wikipedia article).
    fn cobs_encode(data: &[u8]) -> Vec<u8> {
        let mut out = vec![0u8];
        let mut code_at = 0;
        let mut code = 1u8;
        for &b in data {
            if b == 0 {
                out[code_at] = code;
                code_at = out.len();
                out.push(0);
                code = 1;
            } else {
                out.push(b);
                code += 1;
                if code == 0xFF {
                    out[code_at] = code;
                    code_at = out.len();
                    out.push(0);
                    code = 1;
                }
            }
        }
        out[code_at] = code;
        out
    }

    fn packet_bytes(n: usize, seq: u32) -> Vec<u8> {
        let mut p = Vec::new();
        p.extend_from_slice(&MAGIC);
        p.push(VERSION);
        p.push(n as u8);
        p.extend_from_slice(&seq.to_le_bytes());
        p.extend_from_slice(&123_456u32.to_le_bytes());
        p.extend_from_slice(&0.25f32.to_le_bytes());
        for k in 0..3 * n {
            p.extend_from_slice(&((k as i16 - 40) * 7).to_le_bytes());
        }
        p.extend((0..n).map(|i| (i % 3) as u8));
        let crc = crc16_ccitt_false(&p);
        p.extend_from_slice(&crc.to_le_bytes());
        p
    }

    #[test]
    fn crc_check_value() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    }

    #[test]
    fn cobs_round_trip_with_zeros_and_long_runs() {
        let mut out = Vec::new();
        for data in [
            vec![],
            vec![0],
            vec![0, 0],
            vec![1, 2, 0, 3],
            (1..=254).collect::<Vec<u8>>(),
            vec![7; 600],
        ] {
            cobs_decode(&cobs_encode(&data), &mut out).unwrap();
            assert_eq!(out, data);
        }
    }

    #[test]
    fn packets_decode_and_faults_are_named() {
        let mut scratch = Vec::new();
        let good = packet_bytes(25, 77);
        let p = decode_packet(&cobs_encode(&good), &mut scratch).unwrap();
        assert_eq!((p.seq, p.t_us, p.lsb_uT), (77, 123_456, 0.25));
        assert_eq!(p.counts.len(), 75);
        assert_eq!(p.counts[1], -273);
        assert_eq!(p.status[4], 1);
        let mut flipped = good.clone();
        flipped[20] ^= 0x10;
        assert_eq!(decode_packet(&cobs_encode(&flipped), &mut scratch), Err(WireError::Crc));
        let mut magic = good.clone();
        magic[1] = b'X';
        let e = decode_packet(&cobs_encode(&magic), &mut scratch).unwrap_err();
        assert_eq!(e, WireError::Framing("packet: bad magic b'MX' (expected b'MG')".into()));
        let short = &good[..good.len() - 1];
        assert!(
            matches!(decode_packet(&cobs_encode(short), &mut scratch), Err(WireError::Framing(m)) if m.contains("expected 193"))
        );
        assert!(
            matches!(decode_packet(&[3, 1, 0], &mut scratch), Err(WireError::Framing(m)) if m.contains("zero byte inside"))
        );
    }

    #[test]
    fn stream_splits_chunks_bounds_runaways_and_counts_faults_once() {
        let wire = |seq| {
            let mut w = cobs_encode(&packet_bytes(4, seq));
            w.push(0);
            w
        };
        let mut stream = Vec::new();
        stream.extend_from_slice(&[9, 9, 9]); // joined mid-packet: a sync discard
        stream.push(0);
        stream.extend(wire(1));
        stream.push(0); // an empty segment: nothing
        let mut bad = wire(2);
        bad[10] ^= 0x01;
        stream.extend(bad); // CRC
        stream.extend(wire(3));
        for chunk in [1, 2, 7, 64, stream.len()] {
            let mut s = BinaryStream::new(2048);
            let mut seqs = Vec::new();
            let mut total = StreamFaults::default();
            for c in stream.chunks(chunk) {
                let f = s.feed(c, |p| seqs.push(p.seq));
                total.sync_discards += f.sync_discards;
                total.crc_failures += f.crc_failures;
                total.framing_errors += f.framing_errors;
            }
            assert_eq!(seqs, vec![1, 3], "chunk {chunk}");
            let want = StreamFaults {
                sync_discards: 1,
                crc_failures: 1,
                framing_errors: 0,
            };
            assert_eq!(total, want, "chunk {chunk}");
            assert!(s.locked);
        }
        let mut s = BinaryStream::new(64);
        s.feed(&wire(5), |_| {});
        let f = s.feed(&[7u8; 500], |_| panic!("no packet in a runaway"));
        assert_eq!(f.framing_errors, 1);
        assert!(s.buffered() <= 64);
        let mut got = Vec::new();
        let f = s.feed(&[[7u8; 10].as_slice(), &[0], &wire(6)].concat(), |p| got.push(p.seq));
        assert_eq!((got, f), (vec![6], StreamFaults::default()));
    }

    #[test]
    fn counts_saturate_by_range_limit_and_overflow_bit() {
        let counts = [10.0, -32767.0, 0.0, 30000.0, 5.0, 5.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let status = [STATUS_READY, STATUS_READY | STATUS_OVERFLOW, STATUS_SKIPPED, 0];
        let (mut b, mut sat) = (Vec::new(), Vec::new());
        let s = counts_to_ut(&counts, true, &status, 0.5, &[800.0], &mut b, &mut sat);
        assert_eq!(&b[..3], &[5.0, -800.0, 0.0]); // -32767 counts: clipped at -range
        assert_eq!(&sat[..3], &[false, true, false]);
        assert_eq!(&b[3..6], &[800.0, 2.5, 2.5]); // 15000 uT > range: the overflow bit has its axis
        assert!(b[6..9].iter().all(|v| v.is_nan()) && !sat[6..9].iter().any(|&v| v));
        assert_eq!(
            s,
            StatusSummary {
                skipped: 1,
                not_ready: 1,
                saturated: 2
            }
        );
        // the overflow bit alone saturates the whole sensor
        let s = counts_to_ut(&counts[..6], true, &[1, 3], 0.001, &[800.0], &mut b, &mut sat);
        assert_eq!(&sat[3..6], &[true, true, true]);
        assert_eq!(s.saturated, 2);
    }
}
