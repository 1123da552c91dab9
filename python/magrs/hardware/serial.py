"""Serial acquisition: the wire protocols, a bounded stream decoder, a port
reader with stall/loss handling and reconnects, a lossless recorder and a live
tracker.

Two protocols (both documented in ``docs/serial.md``):

* **binary v1** (FORMAT.md section 2): COBS-framed packets ending in ``0x00``,
  little-endian, CRC-16/CCITT-FALSE. :func:`encode_packet` /
  :func:`decode_packet` are the reference codec; :class:`BinaryDecoder` turns
  an arbitrary byte stream into packets.
* **text v1**: one ASCII line per frame, ``seq,t_us,x0,y0,z0,...[*HH]``, with
  an optional ``# magrs text v1 ...`` header line giving ``n_sensors`` and
  ``lsb_uT``; :class:`TextDecoder`.

:class:`Acquisition` sits on top of either decoder (or detects which one the
device speaks): it tracks sequence gaps, unwraps the microcontroller clock,
relates it to the host clock (:class:`ClockSync`) and converts counts to
microtesla with saturation and missing-data flags. :class:`SerialReader` opens
a port with :func:`serial.serial_for_url` (``/dev/tty*``, ``loop://``,
``socket://``) and yields :class:`Frame` objects. :func:`record` and
:func:`track` are the loops behind ``magrs record`` and ``magrs track``.

Every counter is in :class:`Counters`; the exact meaning of each (and which
fault of :mod:`magrs.emulator` maps to which) is in ``docs/serial.md``.
"""

from __future__ import annotations

import binascii
import contextlib
import json
import math
import select
import signal
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Optional, Union

import numpy as np

from ..errors import MagrsError
from ..rig import Rig

# ------------------------------------------------------------------ constants
MAGIC = b"MG"
"""First two bytes of every binary packet."""
VERSION = 1
"""Binary protocol version this module speaks."""
HEADER = struct.Struct("<2sBBIIf")
"""magic, version, n_sensors, seq, t_us, lsb_uT (16 bytes)."""
STATUS_READY = 0x01
"""Status bit 0: the sensor had fresh data."""
STATUS_OVERFLOW = 0x02
"""Status bit 1: the sensor overflowed (saturated)."""
STATUS_SKIPPED = 0x04
"""Status bit 2: the sensor was skipped this frame (no reading)."""
COUNT_LIMIT = 32767
"""Counts at or beyond ±32767 are taken as saturated whatever the status says."""
MAX_SEGMENT = 2048
"""Default bound of the binary input buffer (bytes): above the largest encoded
packet (255 sensors: 1811 bytes). A longer run without ``0x00`` is a framing error."""
MAX_LINE = 8192
"""Default bound of a text line (bytes)."""
PROTOCOLS = ("auto", "binary", "text")
_U32 = 1 << 32
_HALF = 1 << 31


def packet_size(n_sensors: int) -> int:
    """Decoded size in bytes of a binary packet with ``n_sensors`` sensors: ``18 + 7 N``."""
    return HEADER.size + 7 * n_sensors + 2


# ----------------------------------------------------------------------- CRC
def crc16_ccitt_false(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data``: polynomial 0x1021, initial value 0xFFFF,
    no reflection, no final XOR (check value: ``crc16_ccitt_false(b"123456789") == 0x29B1``).

    ``binascii.crc_hqx`` is exactly this CRC with the initial value passed in.
    """
    return binascii.crc_hqx(data, crc)


# ---------------------------------------------------------------------- COBS
def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` without any ``0x00``
    (the delimiter is not appended). Adds 1 byte, plus 1 per 254 bytes of a
    zero-free run."""
    out = bytearray()
    for piece in bytes(data).split(b"\x00"):
        # one block per piece; a piece longer than 254 bytes splits into 0xFF blocks
        while len(piece) >= 254:
            out.append(0xFF)
            out += piece[:254]
            piece = piece[254:]
        out.append(len(piece) + 1)
        out += piece
    return bytes(out)


class CobsError(MagrsError):
    """A segment is not valid COBS."""


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises :class:`CobsError` on a ``0x00``
    inside the data or a code byte pointing past the end."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        c = data[i]
        if c == 0:
            raise CobsError(f"COBS: zero code byte at offset {i}")
        j = i + c
        if j > n:
            raise CobsError(f"COBS: code byte {c} at offset {i} points past the end ({n} bytes)")
        block = data[i + 1 : j]
        if 0 in block:
            raise CobsError(f"COBS: zero byte inside the block at offset {i}")
        out += block
        i = j
        if c < 0xFF and i < n:
            out.append(0)
    return bytes(out)


# ------------------------------------------------------------------- packets
@dataclass
class Packet:
    """One decoded sensor frame, straight from the wire.

    Attributes
    ----------
    seq : int
        Frame counter (u32, wraps).
    t_us : int
        Microcontroller clock, microseconds (u32, wraps).
    lsb_uT : float
        Microtesla per count (1.0 for a text stream sending microtesla).
    counts : ndarray, shape (N, 3)
        Raw values: int16 counts (binary), int64 counts or float64 uT (text).
    status : ndarray of uint8, shape (N,)
        Per-sensor status bits (``STATUS_READY | STATUS_OVERFLOW | STATUS_SKIPPED``).
    t_arrival : float
        Host ``time.perf_counter()`` (s) when the read holding the packet's
        delimiter returned.
    """

    seq: int
    t_us: int
    lsb_uT: float
    counts: np.ndarray
    status: np.ndarray
    t_arrival: float = 0.0

    @property
    def n_sensors(self) -> int:
        return int(self.counts.shape[0])


def encode_packet(seq: int, t_us: int, lsb_uT: float, counts: Any, status: Any = None) -> bytes:
    """Encode one binary v1 packet, COBS-framed and ``0x00``-terminated.

    Parameters
    ----------
    seq, t_us : int
        Frame counter and microcontroller clock (µs); taken modulo 2^32.
    lsb_uT : float
        Microtesla per count (stored as f32).
    counts : array_like of int, shape (N, 3)
        Counts, within int16.
    status : array_like of uint8, shape (N,), optional
        Status bits (default: all ``STATUS_READY``).

    Returns
    -------
    bytes
        The bytes to put on the wire (ends with ``0x00``).
    """
    return cobs_encode(packet_payload(seq, t_us, lsb_uT, counts, status)) + b"\x00"


def packet_payload(seq: int, t_us: int, lsb_uT: float, counts: Any, status: Any = None) -> bytes:
    """The decoded (un-framed) packet bytes including the CRC; see :func:`encode_packet`."""
    c = np.asarray(counts)
    if c.ndim != 2 or c.shape[1] != 3 or not 1 <= c.shape[0] <= 255:
        raise MagrsError(f"counts: expected shape (N, 3) with 1 <= N <= 255, got {c.shape}")
    if c.dtype.kind not in "iu" or (c.size and (c.min() < -32768 or c.max() > 32767)):
        raise MagrsError("counts: must be integers within int16 (-32768..32767)")
    n = c.shape[0]
    s = np.full(n, STATUS_READY, dtype=np.uint8) if status is None else np.asarray(status)
    if s.shape != (n,) or s.dtype.kind not in "iu" or (s.size and (s.min() < 0 or s.max() > 255)):
        raise MagrsError(f"status: expected ({n},) integers 0..255, got shape {s.shape}")
    body = (
        HEADER.pack(MAGIC, VERSION, n, int(seq) % _U32, int(t_us) % _U32, float(lsb_uT))
        + c.astype("<i2").tobytes()
        + s.astype(np.uint8).tobytes()
    )
    return body + struct.pack("<H", crc16_ccitt_false(body))


class PacketError(MagrsError):
    """A decoded segment is not a valid packet; ``kind`` is ``"crc"`` or ``"framing"``."""

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


def decode_packet(segment: bytes, t_arrival: float = 0.0) -> Packet:
    """Decode one COBS segment (without its ``0x00``) into a :class:`Packet`.

    Raises
    ------
    PacketError
        ``kind="framing"`` for invalid COBS, a wrong length for the packet's
        ``n_sensors``, a bad magic or an unknown version; ``kind="crc"`` for a
        CRC mismatch. Checked in that order.
    """
    try:
        p = cobs_decode(segment)
    except CobsError as e:
        raise PacketError(str(e), "framing") from None
    if len(p) < HEADER.size + 2:
        raise PacketError(f"packet: {len(p)} bytes, shorter than the {HEADER.size + 2}-byte minimum", "framing")
    magic, version, n, seq, t_us, lsb = HEADER.unpack_from(p)
    if magic != MAGIC:
        raise PacketError(f"packet: bad magic {magic!r} (expected {MAGIC!r})", "framing")
    if version != VERSION:
        raise PacketError(f"packet: unknown version {version} (this reader speaks {VERSION})", "framing")
    if n == 0 or len(p) != packet_size(n):
        raise PacketError(f"packet: {len(p)} bytes for n_sensors={n}, expected {packet_size(n)}", "framing")
    (crc,) = struct.unpack_from("<H", p, len(p) - 2)
    if crc16_ccitt_false(p[:-2]) != crc:
        raise PacketError("packet: CRC mismatch", "crc")
    counts = np.frombuffer(p, dtype="<i2", count=3 * n, offset=HEADER.size).reshape(n, 3).astype(np.int16)
    status = np.frombuffer(p, dtype=np.uint8, count=n, offset=HEADER.size + 6 * n).copy()
    return Packet(seq=seq, t_us=t_us, lsb_uT=float(lsb), counts=counts, status=status, t_arrival=t_arrival)


# ------------------------------------------------------------------ counters
@dataclass
class Counters:
    """What the reader saw. Every dropped segment or line is counted exactly once.

    Attributes
    ----------
    bytes : int
        Bytes read from the port.
    frames : int
        Valid packets (or text lines) turned into frames.
    crc_failures : int
        Binary: CRC mismatch. Text: checksum mismatch or missing where required.
    framing_errors : int
        Binary: invalid COBS, wrong length, bad magic, unknown version, or a
        run of more than ``max_segment`` bytes without a delimiter (counted
        once; the buffer resynchronises at the next ``0x00``). Text: a line
        that does not parse, or one longer than ``max_line``.
    lost_frames : int
        Frames missing from gaps in ``seq`` (modulo 2^32).
    sequence_gaps : int
        Number of gaps (each one or more lost frames).
    seq_resets : int
        ``seq`` repeated or went backwards (device restart): no frames counted lost.
    saturated : int
        Sensor readings (sensor x frame) with at least one saturated component.
    skipped : int
        Sensor readings the device marked skipped (stored as NaN).
    not_ready : int
        Sensor readings without the data-ready bit (kept: the previous sample).
    sync_discards : int
        The first incomplete segment after opening or reconnecting (a stream
        joined mid-packet), dropped without counting an error.
    reconnects : int
        Successful re-opens of the port after a loss or stall.
    """

    bytes: int = 0
    frames: int = 0
    crc_failures: int = 0
    framing_errors: int = 0
    lost_frames: int = 0
    sequence_gaps: int = 0
    seq_resets: int = 0
    saturated: int = 0
    skipped: int = 0
    not_ready: int = 0
    sync_discards: int = 0
    reconnects: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def summary(self) -> str:
        """One line ``key=value ...``."""
        return " ".join(f"{k}={v}" for k, v in self.as_dict().items())


class _Decoder:
    """Shared state of the two stream decoders."""

    def __init__(self, counters: Counters) -> None:
        self.counters = counters
        self._lenient = True  # first segment after (re)open: failures are sync discards
        self.locked = False  # produced a frame or a header (used by auto-detection)
        self._buf = bytearray()
        self._discarding = False

    def _fail(self, kind: str) -> None:
        if self._lenient:
            self.counters.sync_discards += 1
        elif kind == "crc":
            self.counters.crc_failures += 1
        else:
            self.counters.framing_errors += 1
        self._lenient = False

    def resync(self) -> None:
        """Forget any partial segment (after a reconnect): the next one may be joined mid-way."""
        self._buf.clear()
        self._discarding = False
        self._lenient = True

    def feed(self, data: bytes, t_arrival: float) -> list[Packet]:
        raise NotImplementedError

    def _split(self, data: bytes, delim: bytes, limit: int, on_segment: Callable[[bytes], None]) -> None:
        """Hand each complete segment of the stream (between delimiters) to
        ``on_segment``, in order; the buffer is bounded: a run longer than
        ``limit`` bytes is one framing error and is skipped up to the next
        delimiter."""
        start = 0
        n = len(data)
        while start < n:
            z = data.find(delim, start)
            end = n if z < 0 else z
            if not self._discarding:
                self._buf += data[start:end]
                if len(self._buf) > limit:
                    self._fail("framing")  # runaway: one framing error, skip to the next delimiter
                    self._buf.clear()
                    self._discarding = True
            if z < 0:
                break
            if self._discarding:
                self._discarding = False
            else:
                seg = bytes(self._buf)
                self._buf.clear()
                on_segment(seg)
            start = z + 1


class BinaryDecoder(_Decoder):
    """Binary v1 stream decoder with a bounded buffer.

    Parameters
    ----------
    counters : Counters
        Updated in place (``crc_failures``, ``framing_errors``, ``sync_discards``).
    max_segment : int
        Longest run of bytes without ``0x00`` kept (bytes); a longer one is
        one framing error and is discarded up to the next ``0x00``.
    """

    def __init__(self, counters: Counters, max_segment: int = MAX_SEGMENT) -> None:
        super().__init__(counters)
        if max_segment < packet_size(1) + 1:
            raise MagrsError(f"max_segment: must be >= {packet_size(1) + 1} bytes, got {max_segment}")
        self.max_segment = int(max_segment)

    def feed(self, data: bytes, t_arrival: float = 0.0) -> list[Packet]:
        """Consume bytes; return the packets completed by them (never raises on bad data)."""
        out: list[Packet] = []

        def segment(seg: bytes) -> None:
            if not seg:
                return  # consecutive delimiters
            try:
                out.append(decode_packet(seg, t_arrival))
                self._lenient = False
                self.locked = True
            except PacketError as e:
                self._fail(e.kind)

        self._split(data, b"\x00", self.max_segment, segment)
        return out


class TextDecoder(_Decoder):
    """Text v1 line decoder (see ``docs/serial.md``).

    Parameters
    ----------
    counters : Counters
    lsb_uT : float
        Microtesla per count of data lines until a header says otherwise.
    n_sensors : int, optional
        Expected sensors per line until a header says otherwise (default: the
        first valid line decides).
    max_line : int
        Longest line kept (bytes); a longer one is one framing error.
    """

    def __init__(
        self,
        counters: Counters,
        lsb_uT: float = 100.0 / 3000.0,
        n_sensors: Optional[int] = None,
        max_line: int = MAX_LINE,
    ) -> None:
        super().__init__(counters)
        if not (math.isfinite(lsb_uT) and lsb_uT > 0):
            raise MagrsError(f"lsb_uT: must be finite and > 0, got {lsb_uT!r}")
        self.lsb_uT = float(lsb_uT)
        self.units_uT = False
        self.n_sensors = n_sensors
        self.checksum_required = False
        self.max_line = int(max_line)

    def feed(self, data: bytes, t_arrival: float = 0.0) -> list[Packet]:
        """Consume bytes; return the frames completed by them (never raises on bad data)."""
        out: list[Packet] = []

        def segment(line: bytes) -> None:
            pkt = self._line(line, t_arrival)
            if pkt is not None:
                out.append(pkt)

        self._split(data, b"\n", self.max_line, segment)
        return out

    def _header(self, text: str) -> None:
        tok = text[1:].split()
        if tok[:3] != ["magrs", "text", "v1"]:
            return  # a comment
        kv: dict[str, str] = {}
        for t in tok[3:]:
            if "=" in t:
                k, v = t.split("=", 1)
                kv[k] = v
        try:
            if "n_sensors" in kv:
                n = int(kv["n_sensors"])
                if not 1 <= n <= 255:
                    raise ValueError(n)
                self.n_sensors = n
            if kv.get("units") == "uT":
                self.units_uT = True
            elif "lsb_uT" in kv:
                lsb = float(kv["lsb_uT"])
                if not (math.isfinite(lsb) and lsb > 0):
                    raise ValueError(lsb)
                self.lsb_uT = lsb
                self.units_uT = False
            if "checksum" in kv:
                self.checksum_required = kv["checksum"] == "xor8"
        except ValueError:
            self._fail("framing")
            return
        self.locked = True
        self._lenient = False

    def _line(self, raw: bytes, t_arrival: float) -> Optional[Packet]:
        if raw.endswith(b"\r"):
            raw = raw[:-1]
        if not raw.strip():
            return None
        if raw[:1] == b"#":
            try:
                self._header(raw.decode("ascii"))
            except UnicodeDecodeError:
                pass  # a non-ASCII comment
            return None
        if not raw[:1].isdigit():
            self._fail("framing")
            return None
        star = raw.rfind(b"*")
        if star >= 0:
            ck = raw[star + 1 :]
            body = raw[:star]
            x = 0
            for b in body:
                x ^= b
            try:
                good = len(ck) == 2 and int(ck, 16) == x
            except ValueError:
                good = False
            if not good:
                self._fail("crc")
                return None
            raw = body
            self.checksum_required = True
        elif self.checksum_required:
            self._fail("crc")
            return None
        try:
            fields = raw.decode("ascii").split(",")
            n = self.n_sensors if self.n_sensors is not None else (len(fields) - 2) // 3
            if n < 1 or len(fields) != 2 + 3 * n:
                raise ValueError("field count")
            seq = int(fields[0])
            t_us = int(fields[1])
            if not (0 <= seq < _U32 and 0 <= t_us < _U32):
                raise ValueError("seq or t_us outside u32")
            vals = fields[2:]
            status = np.full(n, STATUS_READY, dtype=np.uint8)
            if self.units_uT:
                counts: np.ndarray = np.zeros((n, 3))
            else:
                counts = np.zeros((n, 3), dtype=np.int64)
            for i in range(n):
                f3 = vals[3 * i : 3 * i + 3]
                if any(v.strip() in ("", "nan", "NaN") for v in f3):
                    status[i] = STATUS_SKIPPED
                    continue
                if self.units_uT:
                    row = [float(v) for v in f3]
                    if not all(math.isfinite(v) for v in row):
                        raise ValueError("non-finite value")
                    counts[i] = row
                else:
                    counts[i] = [int(v) for v in f3]
        except (ValueError, UnicodeDecodeError):
            self._fail("framing")
            return None
        if self.n_sensors is None:
            self.n_sensors = n
        self.locked = True
        self._lenient = False
        return Packet(
            seq=seq,
            t_us=t_us,
            lsb_uT=1.0 if self.units_uT else self.lsb_uT,
            counts=counts,
            status=status,
            t_arrival=t_arrival,
        )


class AutoDecoder(_Decoder):
    """Runs a binary and a text decoder side by side until one of them yields
    a valid packet or header, then speaks that protocol only (adopting its counters)."""

    def __init__(self, counters: Counters, **text_kw: Any) -> None:
        super().__init__(counters)
        self._bin = BinaryDecoder(Counters())
        self._txt = TextDecoder(Counters(), **text_kw)
        self.chosen: Optional[_Decoder] = None

    @property
    def protocol(self) -> Optional[str]:
        if self.chosen is None:
            return None
        return "binary" if isinstance(self.chosen, BinaryDecoder) else "text"

    def resync(self) -> None:
        if self.chosen is not None:
            self.chosen.resync()
        else:
            self._bin.resync()
            self._txt.resync()

    def _adopt(self, d: _Decoder) -> None:
        for k, v in d.counters.as_dict().items():
            if k in ("crc_failures", "framing_errors", "sync_discards"):
                setattr(self.counters, k, getattr(self.counters, k) + v)
        d.counters = self.counters
        self.chosen = d

    def feed(self, data: bytes, t_arrival: float = 0.0) -> list[Packet]:
        if self.chosen is not None:
            return self.chosen.feed(data, t_arrival)
        pb = self._bin.feed(data, t_arrival)
        if self._bin.locked:
            self._adopt(self._bin)
            return pb
        pt = self._txt.feed(data, t_arrival)
        if self._txt.locked:
            self._adopt(self._txt)
            return pt
        return []


def make_decoder(protocol: str, counters: Counters, **text_kw: Any) -> _Decoder:
    """A decoder for ``protocol`` (``"auto"``, ``"binary"`` or ``"text"``)."""
    if protocol == "binary":
        return BinaryDecoder(counters)
    if protocol == "text":
        return TextDecoder(counters, **text_kw)
    if protocol == "auto":
        return AutoDecoder(counters, **text_kw)
    raise MagrsError(f"protocol: expected one of {', '.join(PROTOCOLS)}, got {protocol!r}")


# ---------------------------------------------------------------- conversion
def counts_to_uT(
    counts: np.ndarray, status: np.ndarray, lsb_uT: float, range_uT: float
) -> tuple[np.ndarray, np.ndarray]:
    """Convert one packet's counts to microtesla.

    Rules (``docs/serial.md``): ``B = counts * lsb_uT``; a component at or
    beyond ``±range_uT`` or at ±32767 counts is saturated and stored as
    ``±range_uT`` (its sign); a sensor with the overflow bit whose components
    are all within range has all three stored as saturated (the device could
    not say which axis overflowed); a skipped sensor is NaN.

    Parameters
    ----------
    counts : ndarray, shape (N, 3)
    status : ndarray of uint8, shape (N,)
    lsb_uT, range_uT : float
        Microtesla per count; full-scale range (uT).

    Returns
    -------
    B : ndarray, shape (N, 3)
        Readings, uT (NaN where skipped).
    saturated : ndarray of bool, shape (N, 3)
    """
    b = counts.astype(np.float64) * lsb_uT
    level = range_uT * (1.0 - 1e-6)  # the f32 LSB may put a clipped count a hair under the range
    flags = int(np.bitwise_or.reduce(status)) if status.size else 0
    is_int = counts.dtype.kind in "iu"
    if (
        not flags & (STATUS_OVERFLOW | STATUS_SKIPPED)
        and -level < b.min()
        and b.max() < level
        and not (is_int and (counts.min() <= -COUNT_LIMIT or counts.max() >= COUNT_LIMIT))
    ):
        return b, np.zeros(b.shape, dtype=bool)  # the common case: nothing to flag
    sat = np.abs(b) >= level
    if is_int:
        sat |= np.abs(counts.astype(np.int64)) >= COUNT_LIMIT
    flagged = (status & STATUS_OVERFLOW) != 0
    sat[flagged & ~sat.any(axis=1)] = True
    b = np.where(sat, np.where(b < 0, -range_uT, range_uT), b)
    skipped = (status & STATUS_SKIPPED) != 0
    b[skipped] = np.nan
    sat[skipped] = False
    return b, sat


# ---------------------------------------------------------------- clock sync
class ClockSync:
    """Relate the microcontroller clock to the host clock.

    The host time of arrival is ``t_host = offset + (1 + drift) t_mcu +
    delay`` with a positive, random transport delay. The lower envelope of
    ``t_host - t_mcu`` is the delay-free relation: the minimum of each
    ``window_s`` window is kept (the last ``n_windows``) and a straight line
    fitted through those minima gives ``offset`` and ``drift``.

    Parameters
    ----------
    window_s : float
        Width of the windows whose minimum offset is kept (s of MCU time).
    n_windows : int
        Windows kept for the fit.
    """

    def __init__(self, window_s: float = 1.0, n_windows: int = 120) -> None:
        self.window_s = float(window_s)
        self._mins: deque[tuple[float, float]] = deque(maxlen=int(n_windows))
        self._cur: Optional[tuple[float, float]] = None
        self._cur_start = 0.0
        self.offset_s = math.nan
        self.drift = 0.0
        self._t_ref = 0.0

    def update(self, t_mcu: float, t_host: float) -> None:
        """Add one (MCU time, host time) pair, both in s."""
        o = t_host - t_mcu
        if self._cur is not None and (t_mcu - self._cur_start >= self.window_s or t_mcu < self._cur_start):
            self._mins.append(self._cur)
            self._cur = None
            self._fit()
        if self._cur is None:
            self._cur = (t_mcu, o)
            self._cur_start = t_mcu
        elif o < self._cur[1]:
            self._cur = (t_mcu, o)
        if not self._mins:  # no full window yet: the running minimum, no drift
            self._t_ref, self.offset_s = self._cur

    def _fit(self) -> None:
        pts = list(self._mins)
        if len(pts) == 1:
            self._t_ref, self.offset_s = pts[0]
            self.drift = 0.0
            return
        t = np.array([p[0] for p in pts])
        o = np.array([p[1] for p in pts])
        tr = float(t.mean())
        slope, icpt = np.polyfit(t - tr, o, 1)
        self.drift = float(slope)
        self._t_ref = tr
        self.offset_s = float(icpt)

    def host_time(self, t_mcu: float) -> float:
        """Estimated delay-free host time (s) of an MCU time (s)."""
        return t_mcu + self.offset_s + self.drift * (t_mcu - self._t_ref)

    @property
    def drift_ppm(self) -> float:
        """MCU clock rate error against the host, parts per million (positive: MCU slow)."""
        return self.drift * 1e6

    def as_dict(self) -> dict[str, float]:
        return {
            "offset_s": float(self.offset_s),
            "drift_ppm": float(self.drift_ppm),
            "reference_mcu_s": float(self._t_ref),
        }


# --------------------------------------------------------------------- frames
@dataclass
class Frame:
    """One frame ready for use.

    Attributes
    ----------
    seq : int
        Frame counter (u32).
    t : float
        Unwrapped microcontroller clock, s (the recording's frame time).
    B : ndarray, shape (N, 3)
        Readings, uT; NaN for skipped sensors, ±range_uT where saturated.
    saturated : ndarray of bool, shape (N, 3)
    t_arrival : float
        Host ``time.perf_counter()`` (s) when the packet's last byte was read.
    t_host : float
        Estimated host wall-clock time of the sample (UNIX s, via :class:`ClockSync`).
    packet : Packet
        The raw packet.
    """

    seq: int
    t: float
    B: np.ndarray
    saturated: np.ndarray
    t_arrival: float
    t_host: float
    packet: Packet


class Acquisition:
    """Bytes in, frames out: decoding, sequence and clock tracking, unit conversion.

    Parameters
    ----------
    protocol : str
        ``"auto"`` (detect), ``"binary"`` or ``"text"``.
    range_uT : float
        Full-scale range (saturation level), uT.
    lsb_uT : float
        Counts-to-uT for text lines before a header gives it.
    n_sensors : int, optional
        Sensors expected from text lines before a header gives it.
    counters : Counters, optional
        Shared counters (default: new ones).
    """

    def __init__(
        self,
        protocol: str = "auto",
        *,
        range_uT: float = 800.0,
        lsb_uT: float = 100.0 / 3000.0,
        n_sensors: Optional[int] = None,
        counters: Optional[Counters] = None,
    ) -> None:
        if not (math.isfinite(range_uT) and range_uT > 0):
            raise MagrsError(f"range_uT: must be finite and > 0, got {range_uT!r}")
        self.counters = counters if counters is not None else Counters()
        self.decoder = make_decoder(protocol, self.counters, lsb_uT=lsb_uT, n_sensors=n_sensors)
        self.range_uT = float(range_uT)
        self.clock = ClockSync()
        self._last_seq: Optional[int] = None
        self._last_raw_t: Optional[int] = None
        self._t_unwrapped = 0
        self._wall_minus_perf = time.time() - time.perf_counter()

    @property
    def protocol(self) -> Optional[str]:
        """The protocol spoken (``None`` while auto-detection has not decided)."""
        d = self.decoder
        if isinstance(d, AutoDecoder):
            return d.protocol
        return "binary" if isinstance(d, BinaryDecoder) else "text"

    def resync(self) -> None:
        """Drop partial input (after a reconnect)."""
        self.decoder.resync()

    def feed(self, data: bytes, t_arrival: Optional[float] = None) -> list[Frame]:
        """Consume bytes read at host time ``t_arrival`` (``perf_counter`` s);
        return the frames they complete. Never raises on bad data."""
        ta = time.perf_counter() if t_arrival is None else t_arrival
        self.counters.bytes += len(data)
        return [self._frame(p) for p in self.decoder.feed(data, ta)]

    def _frame(self, p: Packet) -> Frame:
        c = self.counters
        c.frames += 1
        if self._last_seq is not None:
            d = (p.seq - self._last_seq) % _U32
            if d == 0 or d >= _HALF:
                c.seq_resets += 1
                self.clock = ClockSync()  # a restarted device restarts its clock too
            elif d > 1:
                c.lost_frames += d - 1
                c.sequence_gaps += 1
        self._last_seq = p.seq
        if self._last_raw_t is None:
            self._t_unwrapped = p.t_us
        else:
            dt = (p.t_us - self._last_raw_t) % _U32
            self._t_unwrapped += dt if dt < _HALF else dt - _U32
        self._last_raw_t = p.t_us
        t = self._t_unwrapped * 1e-6
        self.clock.update(t, p.t_arrival + self._wall_minus_perf)
        b, sat = counts_to_uT(p.counts, p.status, p.lsb_uT, self.range_uT)
        if p.status.min() != STATUS_READY or p.status.max() != STATUS_READY:
            c.skipped += int(((p.status & STATUS_SKIPPED) != 0).sum())
            c.not_ready += int(((p.status & (STATUS_READY | STATUS_SKIPPED)) == 0).sum())
        if sat.any():
            c.saturated += int(sat.any(axis=1).sum())
        return Frame(
            seq=p.seq, t=t, B=b, saturated=sat, t_arrival=p.t_arrival, t_host=self.clock.host_time(t), packet=p
        )


# --------------------------------------------------------------------- reader
class SerialPortError(MagrsError):
    """The serial port could not be opened, vanished or stalled."""


class SerialReader:
    """Read frames from a serial port (or anything :func:`serial.serial_for_url` opens).

    Parameters
    ----------
    port : str or serial.SerialBase
        ``/dev/ttyUSB0``, ``/dev/pts/7``, ``loop://``, ``socket://host:port``,
        ...; or an already-open pyserial port (not re-opened on loss).
    baudrate : int
        Line speed (ignored by pseudo-terminals and sockets).
    protocol : str
        ``"auto"``, ``"binary"`` or ``"text"``.
    rig : Rig, optional
        Gives the saturation range and, for text lines without a header, the
        counts-to-uT factor and the sensor count (default: the paper's rig values).
    timeout : float
        Longest a single :meth:`read` blocks, s (keeps Ctrl-C and stall checks responsive).
    stall_timeout : float, optional
        No byte for this long (s) is a stall: an error, or a reconnect.
    reconnect : bool
        On loss or stall, re-open the same URL with exponential backoff
        (0.1 s doubling to 2 s) instead of raising.
    reconnect_timeout : float, optional
        Give up reconnecting after this long (s); default: keep trying until stopped.
    """

    def __init__(
        self,
        port: Any,
        *,
        baudrate: int = 921600,
        protocol: str = "auto",
        rig: Optional[Rig] = None,
        timeout: float = 0.05,
        stall_timeout: Optional[float] = None,
        reconnect: bool = False,
        reconnect_timeout: Optional[float] = None,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise MagrsError(f"protocol: expected one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        if stall_timeout is not None and not stall_timeout > 0:
            raise MagrsError(f"stall_timeout: must be > 0 s, got {stall_timeout!r}")
        if not timeout > 0:
            raise MagrsError(f"timeout: must be > 0 s, got {timeout!r}")
        r = rig if rig is not None else Rig.default()
        self.acq = Acquisition(
            protocol,
            range_uT=r.sensor.range_uT,
            lsb_uT=r.sensor.lsb_uT,
            n_sensors=r.n_sensors if rig is not None else None,
        )
        self.counters = self.acq.counters
        self.baudrate = int(baudrate)
        self.timeout = float(timeout)
        self.stall_timeout = stall_timeout
        self.reconnect = bool(reconnect)
        self.reconnect_timeout = reconnect_timeout
        self._stop = threading.Event()
        self._queue: deque[Frame] = deque()
        self._owned = isinstance(port, str)
        self.url = port if isinstance(port, str) else str(getattr(port, "port", None) or repr(port))
        self._port: Any = None if self._owned else port
        self._fd: Optional[int] = None
        self._last_data = time.perf_counter()
        if self._owned:
            self._port = self._open()

    def _open(self) -> Any:
        import serial

        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            raise SerialPortError(f"serial port {self.url}: cannot open ({e})") from None
        self._fd = None
        with contextlib.suppress(Exception):
            fd = port.fileno()
            if isinstance(fd, int) and fd >= 0:
                # wait with select() here and read whatever is there without blocking:
                # one read per burst, on device files and sockets alike
                port.timeout = 0
                self._fd = fd
        return port

    @property
    def protocol(self) -> Optional[str]:
        return self.acq.protocol

    def stop(self) -> None:
        """Ask a blocking :meth:`read` or a reconnect loop to return (thread- and signal-safe)."""
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Close the port (if this reader opened it)."""
        if self._owned and self._port is not None:
            with contextlib.suppress(Exception):
                self._port.close()
        self._port = None

    def __enter__(self) -> SerialReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def read(self, max_frames: Optional[int] = None) -> list[Frame]:
        """Frames available now, after blocking at most ``timeout`` s for bytes.

        Raises
        ------
        SerialPortError
            The port vanished or stalled and ``reconnect`` is off (or gave up).
        """
        if not self._queue and not self._stop.is_set():
            self._fill()
        k = len(self._queue) if max_frames is None else min(max_frames, len(self._queue))
        return [self._queue.popleft() for _ in range(k)]

    def __iter__(self) -> Iterator[Frame]:
        while not self._stop.is_set():
            yield from self.read()

    def _fill(self) -> None:
        import serial

        try:
            if self._port is None:
                raise serial.SerialException("port is closed")
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], self.timeout)
                data = self._port.read(65536) if ready else b""
                if ready and not data:
                    raise serial.SerialException("device reports readiness to read but returned no data")
            else:
                n = self._port.in_waiting
                data = self._port.read(n if n else 1)
                if data and not n:
                    more = self._port.in_waiting
                    if more:
                        data += self._port.read(more)
        except (serial.SerialException, OSError) as e:
            self._lost(f"lost ({e})")
            return
        now = time.perf_counter()
        if data:
            self._last_data = now
            self._queue.extend(self.acq.feed(data, now))
        elif self.stall_timeout is not None and now - self._last_data > self.stall_timeout:
            self._lost(f"stalled (no data for {self.stall_timeout:g} s)")

    def _lost(self, why: str) -> None:
        if not (self.reconnect and self._owned):
            self.close()
            raise SerialPortError(f"serial port {self.url}: {why}")
        self.close()
        t0 = time.perf_counter()
        delay = 0.1
        while not self._stop.is_set():
            try:
                self._port = self._open()
            except SerialPortError as e:
                if self.reconnect_timeout is not None and time.perf_counter() - t0 > self.reconnect_timeout:
                    raise SerialPortError(
                        f"serial port {self.url}: {why}; gave up reconnecting after {self.reconnect_timeout:g} s ({e})"
                    ) from None
                self._stop.wait(delay)
                delay = min(2.0, delay * 2)
                continue
            self.counters.reconnects += 1
            self.acq.resync()
            self._last_data = time.perf_counter()
            print(f"magrs: serial port {self.url}: {why}; reconnected", file=sys.stderr, flush=True)
            return


# ------------------------------------------------------------ stop handling
@contextlib.contextmanager
def _stop_on_signals(reader: SerialReader, state: dict[str, Any]) -> Iterator[None]:
    """Within the block, SIGINT/SIGTERM only ask the reader to stop (so no
    exception can tear a file write apart); the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        state["signal"] = signal.Signals(signum).name
        reader.stop()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


# --------------------------------------------------------------------- record
@dataclass
class RunResult:
    """Outcome of :func:`record` or :func:`track`.

    Attributes
    ----------
    frames : int
        Frames written (recorded or tracked).
    counters : Counters
    reason : str
        Why the loop ended: ``"frames"``, ``"seconds"``, ``"SIGINT"``,
        ``"SIGTERM"``, ``"stopped"`` or ``"port"`` (see ``error``).
    error : str, optional
        The port error message when ``reason == "port"``.
    protocol : str, optional
    clock : dict
        :meth:`ClockSync.as_dict`.
    latency_us : ndarray
        Per-frame packet-to-pose latency (µs, :func:`track` only).
    """

    frames: int
    counters: Counters
    reason: str
    error: Optional[str] = None
    protocol: Optional[str] = None
    clock: dict[str, float] = field(default_factory=dict)
    latency_us: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "frames_written": self.frames,
            "reason": self.reason,
            "error": self.error,
            "protocol": self.protocol,
            "counters": self.counters.as_dict(),
            "clock": self.clock,
        }
        if self.latency_us.size:
            d["latency_us"] = latency_stats(self.latency_us)
        return d


def latency_stats(lat_us: np.ndarray) -> dict[str, float]:
    """Mean, p50, p99 and max of latencies (µs)."""
    a = np.asarray(lat_us, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def _check_rig(frame: Frame, rig: Rig) -> None:
    if frame.B.shape[0] != rig.n_sensors:
        raise MagrsError(
            f"the device sends {frame.B.shape[0]} sensors per frame but the rig has {rig.n_sensors} "
            "(give the matching rig with --rig)"
        )


def _loop(
    reader: SerialReader,
    rig: Rig,
    on_frames: Callable[[list[Frame]], None],
    *,
    frames: Optional[int],
    seconds: Optional[float],
    idle: Optional[Callable[[], None]] = None,
    state: dict[str, Any],
) -> tuple[int, str, Optional[str]]:
    """Shared acquisition loop; returns (frames handled, reason, error).
    Run it inside :func:`_stop_on_signals` with the same ``state``."""
    n = 0
    t_end = None if seconds is None else time.perf_counter() + seconds
    reason = "stopped"
    error: Optional[str] = None
    while True:
        if reader.stopped:
            reason = state.get("signal", "stopped")
            break
        if frames is not None and n >= frames:
            reason = "frames"
            break
        if t_end is not None and time.perf_counter() >= t_end:
            reason = "seconds"
            break
        try:
            got = reader.read(None if frames is None else frames - n)
        except SerialPortError as e:
            reason, error = "port", str(e)
            break
        if got:
            if n == 0:
                _check_rig(got[0], rig)
            on_frames(got)
            n += len(got)
        if idle is not None:
            idle()
    return n, reason, error


def record(
    port: Any,
    out: Union[str, Path],
    rig: Rig,
    *,
    frames: Optional[int] = None,
    seconds: Optional[float] = None,
    protocol: str = "auto",
    baudrate: int = 921600,
    stall_timeout: Optional[float] = 5.0,
    reconnect: bool = False,
    reconnect_timeout: Optional[float] = None,
    description: str = "",
    reader: Optional[SerialReader] = None,
) -> RunResult:
    """Record frames from a port into a recording file (FORMAT.md section 1).

    Frames are appended as they arrive (batched: at least every 0.1 s) with
    :class:`magrs.io.RecordingWriter`; frame time ``t`` is the unwrapped MCU
    clock in s. SIGINT/SIGTERM, a lost port or a stall end the loop cleanly:
    every frame received is in the file and the file is valid. The counters
    and the clock fit are stored in the root attribute ``acquisition`` (JSON,
    an optional extension of FORMAT.md section 1).

    Parameters
    ----------
    port : str or serial.SerialBase
        See :class:`SerialReader`.
    out : path
        Recording to write.
    rig : Rig
        Stored in the file; its sensor count must match the device.
    frames, seconds : optional
        Stop after this many frames / this long (s, host time); default: until stopped.
    protocol, baudrate, stall_timeout, reconnect, reconnect_timeout
        See :class:`SerialReader`.
    description : str
        Free text stored in the file.
    reader : SerialReader, optional
        Use this reader instead of opening ``port``.

    Returns
    -------
    RunResult
    """
    from ..io import RecordingWriter

    _check_limits(frames, seconds)
    reader_kw = _reader_options(protocol, baudrate, rig, stall_timeout, reconnect, reconnect_timeout)
    rd = reader or SerialReader(port, **reader_kw)
    pend_t: list[float] = []
    pend_b: list[np.ndarray] = []
    last = [time.perf_counter()]
    try:
        writer = RecordingWriter(out, rig, source="measured", description=description or f"magrs record {rd.url}")
    except OSError as e:
        if reader is None:
            rd.close()
        raise MagrsError(f"{out}: cannot create the recording ({e})") from None

    def flush() -> None:
        if pend_t:
            writer.append(np.array(pend_t), np.stack(pend_b))
            pend_t.clear()
            pend_b.clear()
        last[0] = time.perf_counter()

    def on_frames(fr: list[Frame]) -> None:
        for f in fr:
            pend_t.append(f.t)
            pend_b.append(f.B)
        if len(pend_t) >= 256:
            flush()

    def idle() -> None:
        if time.perf_counter() - last[0] >= 0.1:
            flush()

    state: dict[str, Any] = {}
    with _stop_on_signals(rd, state):
        try:
            _, reason, error = _loop(rd, rig, on_frames, frames=frames, seconds=seconds, idle=idle, state=state)
        finally:
            try:
                flush()
            finally:
                writer.close()
                if reader is None:
                    rd.close()
    res = RunResult(
        frames=writer.count,
        counters=rd.counters,
        reason=reason,
        error=error,
        protocol=rd.protocol,
        clock=rd.acq.clock.as_dict(),
    )
    _annotate(out, res)
    return res


def _annotate(path: Union[str, Path], res: RunResult) -> None:
    import h5py

    with contextlib.suppress(Exception), h5py.File(path, "a") as f:
        f.attrs["acquisition"] = json.dumps(res.as_dict())


def _reader_options(
    protocol: str,
    baudrate: int,
    rig: Rig,
    stall_timeout: Optional[float],
    reconnect: bool,
    reconnect_timeout: Optional[float],
) -> dict[str, Any]:
    """The :class:`SerialReader` options shared by :func:`record` and :func:`track`."""
    return {
        "baudrate": baudrate,
        "protocol": protocol,
        "rig": rig,
        "stall_timeout": stall_timeout,
        "reconnect": reconnect,
        "reconnect_timeout": reconnect_timeout,
    }


def _check_limits(frames: Optional[int], seconds: Optional[float]) -> None:
    if frames is not None and frames < 1:
        raise MagrsError(f"frames: must be >= 1, got {frames}")
    if seconds is not None and not seconds > 0:
        raise MagrsError(f"seconds: must be > 0, got {seconds}")


# ---------------------------------------------------------------------- track
@dataclass
class TrackedPose:
    """One live pose (what ``magrs track --json`` prints per frame).

    Attributes
    ----------
    seq : int
    t : float
        Unwrapped MCU time, s.
    pose : ndarray, shape (6,)
        x, y, z (mm) and unit north-pole axis; NaN when no solution.
    residual_uT : float
    converged : bool
    latency_us : float
        From the packet's complete arrival (delimiter read) to the pose, µs.
    """

    seq: int
    t: float
    pose: np.ndarray
    residual_uT: float
    converged: bool
    latency_us: float

    def as_json(self) -> str:
        p = [None if not math.isfinite(v) else round(float(v), 6) for v in self.pose]
        r = None if not math.isfinite(self.residual_uT) else round(self.residual_uT, 6)
        return json.dumps(
            {
                "seq": self.seq,
                "t": round(self.t, 6),
                "pose": p,
                "residual_uT": r,
                "converged": bool(self.converged),
                "latency_us": round(self.latency_us, 1),
            }
        )


class Tracker:
    """A live stream through :class:`magrs.Tracker` (the pipeline), one
    :class:`Frame` at a time, with the packet-to-pose latency.

    Parameters
    ----------
    rig : Rig
    model : str
        Source model name (``"dipole"``, ``"octupole"``, ``"exact"``).
    min_components : int
        Frames with fewer usable components (finite, unsaturated) get a NaN pose.
    lut, pirnet, calibrated :
        The correction / calibrated base of :class:`magrs.Tracker`.
    """

    def __init__(
        self,
        rig: Rig,
        model: str = "dipole",
        min_components: int = 5,
        *,
        lut: Any = None,
        pirnet: Any = None,
        calibrated: Any = None,
    ) -> None:
        from ..pipeline import Tracker as Pipeline

        if model not in ("dipole", "octupole", "exact"):
            raise MagrsError(f"model: unknown model {model!r} (available: dipole, octupole, exact)")
        self.rig = rig
        self.pipeline = Pipeline(
            rig, source=model, model=calibrated, pirnet=pirnet, lut=lut, min_components=min_components
        )

    def step(self, frame: Frame) -> TrackedPose:
        """Solve one frame; the latency is measured up to the return."""
        b = np.where(frame.saturated, np.nan, frame.B)
        r = self.pipeline.step(b, frame.t)
        lat = (time.perf_counter() - frame.t_arrival) * 1e6
        return TrackedPose(
            seq=frame.seq, t=frame.t, pose=r.pose, residual_uT=r.residual_uT, converged=r.converged, latency_us=lat
        )


class _Display:
    """A one-line live status on a terminal, refreshed at most ``hz`` times a second."""

    def __init__(self, stream: IO[str], hz: float = 10.0) -> None:
        self.stream = stream
        self.period = 1.0 / hz
        self._last = 0.0
        self._n0 = 0
        self._t0 = time.perf_counter()
        self.shown = False

    def update(self, n: int, tp: Optional[TrackedPose], counters: Counters, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._last < self.period:
            return
        rate = (n - self._n0) / max(now - self._t0, 1e-9)
        self._n0, self._t0, self._last = n, now, now
        pos = "no pose"
        if tp is not None and np.all(np.isfinite(tp.pose)):
            x, y, z = tp.pose[:3]
            pos = f"x {x:7.2f} y {y:7.2f} z {z:7.2f} mm  res {tp.residual_uT:6.3f} uT  lat {tp.latency_us:6.0f} us"
        c = counters
        line = (
            f"{rate:6.1f} Hz  {n} frames  {pos}  lost {c.lost_frames} crc {c.crc_failures} "
            f"framing {c.framing_errors} sat {c.saturated}"
        )
        self.stream.write("\r\x1b[2K" + line)
        self.stream.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()


class _PoseSink:
    """Collects poses; ``.csv`` is written incrementally, HDF5 at the end."""

    def __init__(self, path: Optional[Union[str, Path]], model: str) -> None:
        self.path = None if path is None else Path(path)
        self.model = model
        self.csv: Optional[IO[str]] = None
        self.poses: list[np.ndarray] = []
        self.resid: list[float] = []
        self.conv: list[bool] = []
        self._last_flush = time.perf_counter()
        if self.path is not None and self.path.suffix.lower() == ".csv":
            self.csv = open(self.path, "w")
            self.csv.write("seq,t,x,y,z,mx,my,mz,residual_uT,converged,latency_us\n")

    def add(self, tp: TrackedPose) -> None:
        if self.path is None:
            return
        if self.csv is not None:
            vals = ",".join(f"{v:.6f}" for v in tp.pose)
            self.csv.write(f"{tp.seq},{tp.t:.6f},{vals},{tp.residual_uT:.6f},{int(tp.converged)},{tp.latency_us:.1f}\n")
            now = time.perf_counter()
            if now - self._last_flush > 0.1:
                self.csv.flush()
                self._last_flush = now
        else:
            self.poses.append(tp.pose)
            self.resid.append(tp.residual_uT)
            self.conv.append(tp.converged)

    def close(self) -> None:
        from ..io import write_poses

        if self.csv is not None:
            self.csv.close()
            self.csv = None
        elif self.path is not None:
            n = len(self.poses)
            write_poses(
                self.path,
                np.array(self.poses).reshape(n, 6),
                np.array(self.resid, dtype=np.float64),
                np.array(self.conv, dtype=bool),
                model=f"{self.model} (live, magrs track)",
            )


class _View:
    """Optional live 3D view (matplotlib, imported lazily), refreshed at most 10 Hz."""

    def __init__(self, rig: Rig) -> None:
        import os

        try:
            import matplotlib
        except ImportError:
            raise MagrsError("--view needs matplotlib (pip install 'magrs[plot]')") from None
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise MagrsError("--view: no display (DISPLAY is not set); run without --view or on a desktop")
        import matplotlib.pyplot as plt

        if matplotlib.get_backend().lower() in ("agg", "pdf", "svg", "ps", "template"):
            raise MagrsError(f"--view: matplotlib backend {matplotlib.get_backend()!r} cannot show a window")
        self.plt = plt
        plt.ion()
        self.fig = plt.figure("magrs track")
        self.ax = self.fig.add_subplot(projection="3d")
        s = rig.sensor_positions
        self.ax.scatter(s[:, 0], s[:, 1], s[:, 2], marker="s", color="0.5")
        lo, hi = rig.workspace.as_array()
        self.ax.set_xlim(lo[0], hi[0])
        self.ax.set_ylim(lo[1], hi[1])
        self.ax.set_zlim(0, hi[2])
        self.ax.set_xlabel("x (mm)")
        self.ax.set_ylabel("y (mm)")
        self.ax.set_zlabel("z (mm)")
        (self.pt,) = self.ax.plot([], [], [], "ro")
        self.quiver: Any = None
        self._last = 0.0

    def update(self, tp: TrackedPose) -> None:
        now = time.perf_counter()
        if now - self._last < 0.1 or not np.all(np.isfinite(tp.pose)):
            return
        self._last = now
        p = tp.pose
        self.pt.set_data_3d([p[0]], [p[1]], [p[2]])
        if self.quiver is not None:
            self.quiver.remove()
        self.quiver = self.ax.quiver(p[0], p[1], p[2], p[3], p[4], p[5], length=20.0, color="r")
        self.plt.pause(0.001)


def track(
    port: Any,
    rig: Rig,
    *,
    model: str = "dipole",
    frames: Optional[int] = None,
    seconds: Optional[float] = None,
    protocol: str = "auto",
    baudrate: int = 921600,
    stall_timeout: Optional[float] = 5.0,
    reconnect: bool = False,
    reconnect_timeout: Optional[float] = None,
    out: Optional[Union[str, Path]] = None,
    json_out: Optional[IO[str]] = None,
    display: Optional[IO[str]] = None,
    view: bool = False,
    on_pose: Optional[Callable[[TrackedPose, Frame], None]] = None,
    reader: Optional[SerialReader] = None,
    lut: Any = None,
    pirnet: Any = None,
    calibrated: Optional[dict[str, Any]] = None,
) -> RunResult:
    """Live poses from a port: warm-started LM per frame.

    Parameters
    ----------
    port, rig, frames, seconds, protocol, baudrate, stall_timeout, reconnect, reconnect_timeout
        See :func:`record`.
    model : str
        Source model.
    lut, pirnet : optional
        The paper's pipeline: a :class:`magrs.lut.LookupTable` applied to the
        dipole estimate, or (without a table) LM on a loaded PIRNet model.
    calibrated : dict, optional
        A calibrated model (``magrs diagnose``'s model.json, loaded by
        :func:`magrs.diagnose.load_model`); poses then come in its reference frame.
    out : path, optional
        Poses to write: ``.csv`` (incremental) or HDF5 (FORMAT.md section 4,
        written when the loop ends, also on Ctrl-C or port loss).
    json_out : text stream, optional
        One JSON object per frame (:meth:`TrackedPose.as_json`), flushed per frame.
    display : text stream, optional
        A terminal for the live one-line status (≤ 10 Hz).
    view : bool
        Open a live 3D matplotlib view.
    on_pose : callable, optional
        Called with each (:class:`TrackedPose`, :class:`Frame`).
    reader : SerialReader, optional
        Use this reader instead of opening ``port``.

    Returns
    -------
    RunResult
        With ``latency_us`` per frame.
    """
    _check_limits(frames, seconds)
    tracker = Tracker(rig, model, lut=lut, pirnet=pirnet, calibrated=calibrated)
    viewer = _View(rig) if view else None
    reader_kw = _reader_options(protocol, baudrate, rig, stall_timeout, reconnect, reconnect_timeout)
    rd = reader or SerialReader(port, **reader_kw)
    sink = _PoseSink(out, model)
    disp = _Display(display) if display is not None else None
    lat: list[float] = []
    last: list[Optional[TrackedPose]] = [None]
    count = [0]

    def on_frames(fr: list[Frame]) -> None:
        for f in fr:
            tp = tracker.step(f)
            lat.append(tp.latency_us)
            last[0] = tp
            count[0] += 1
            sink.add(tp)
            if json_out is not None:
                json_out.write(tp.as_json() + "\n")
                json_out.flush()
            if on_pose is not None:
                on_pose(tp, f)
            if viewer is not None:
                viewer.update(tp)
        if disp is not None:
            disp.update(count[0], last[0], rd.counters)

    state: dict[str, Any] = {}
    with _stop_on_signals(rd, state):
        try:
            n, reason, error = _loop(rd, rig, on_frames, frames=frames, seconds=seconds, state=state)
        finally:
            try:
                sink.close()
            finally:
                if disp is not None:
                    disp.update(count[0], last[0], rd.counters, force=True)
                    disp.close()
                if reader is None:
                    rd.close()
    return RunResult(
        frames=n,
        counters=rd.counters,
        reason=reason,
        error=error,
        protocol=rd.protocol,
        clock=rd.acq.clock.as_dict(),
        latency_us=np.array(lat),
    )


__all__ = [
    "MAGIC",
    "PROTOCOLS",
    "STATUS_OVERFLOW",
    "STATUS_READY",
    "STATUS_SKIPPED",
    "Acquisition",
    "AutoDecoder",
    "BinaryDecoder",
    "ClockSync",
    "CobsError",
    "Counters",
    "Frame",
    "Packet",
    "PacketError",
    "RunResult",
    "SerialPortError",
    "SerialReader",
    "TextDecoder",
    "TrackedPose",
    "Tracker",
    "cobs_decode",
    "cobs_encode",
    "counts_to_uT",
    "crc16_ccitt_false",
    "decode_packet",
    "encode_packet",
    "latency_stats",
    "packet_payload",
    "packet_size",
    "record",
    "track",
]
