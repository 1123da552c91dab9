"""The serial wire protocols: constants, CRC, COBS, the packet codec, the
bounded stream decoders and the counts-to-microtesla conversion.

Two protocols (both documented in ``docs/serial.md``):

* **binary v1** (``docs/formats.md`` section 2): COBS-framed packets ending in
  ``0x00``, little-endian, CRC-16/CCITT-FALSE. :func:`encode_packet` /
  :func:`decode_packet` are the reference codec; :class:`BinaryDecoder` turns
  an arbitrary byte stream into packets.
* **text v1**: one ASCII line per frame, ``seq,t_us,x0,y0,z0,...[*HH]``, with
  an optional ``# magrs text v1 ...`` header line giving ``n_sensors`` and
  ``lsb_uT``; :class:`TextDecoder`.

:class:`AutoDecoder` (``protocol="auto"``) detects which one a device speaks.
Every dropped segment or line is counted once in :class:`Counters`; the exact
meaning of each counter (and which fault of :mod:`magrs.hardware.emulator`
maps to which) is in ``docs/serial.md``. Pure bytes in, packets out: no port,
no clock, no file.
"""

from __future__ import annotations

import binascii
import contextlib
import math
import struct
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Optional, Union

import numpy as np

from .. import _core
from ..errors import MagrsError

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
    inside the data or a code byte pointing past the end (the core's decoder)."""
    out, why = _core.cobs_decode(bytes(data))
    if out is None:
        raise CobsError(str(why))
    return out


def sleep_unless_stopped(stop: threading.Event, seconds: float, slice_s: float = 0.02) -> bool:
    """Sleep ``seconds`` (in slices of at most ``slice_s``) unless ``stop`` is set; True when it was.

    The waits of the acquisition and emulator loops use this rather than ``stop.wait``:
    their SIGINT/SIGTERM handlers set ``stop`` in the main thread, and a handler that runs
    while the main thread is inside ``Event.wait`` (holding the event's own lock between
    entering and releasing it) deadlocks on that lock; here the main thread never holds it.
    """
    if not seconds > 0.0:  # also NaN: no sleep
        return stop.is_set()
    t_end = time.perf_counter() + seconds
    while not stop.is_set():
        left = t_end - time.perf_counter()
        if left <= 0.0:
            return False
        time.sleep(min(left, slice_s))
    return True


class StopFlag(threading.Event):
    """A stop request: a :class:`threading.Event` whose :meth:`set` takes no lock.

    ``threading.Event.set`` takes the event's lock; a SIGINT/SIGTERM handler that
    calls it while the main thread is itself inside ``set`` (a second Ctrl-C during
    the first handler) waits on that lock for ever. Here ``set`` is one attribute
    store (atomic under the GIL) and :meth:`wait` polls in slices (nothing waits on
    the lock, so ``set`` has no one to notify). The stop events of the serial
    reader and the emulator are StopFlags.
    """

    def __init__(self) -> None:
        super().__init__()
        self._requested = False

    def set(self) -> None:
        self._requested = True

    def clear(self) -> None:
        self._requested = False

    def is_set(self) -> bool:
        return self._requested

    def wait(self, timeout: Optional[float] = None) -> bool:
        """Block until set (True) or ``timeout`` s have passed (False)."""
        if timeout is None:
            while not self._requested:
                time.sleep(0.02)
            return True
        return sleep_unless_stopped(self, timeout)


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


Conversion = tuple[np.ndarray, np.ndarray, int, int, int]
"""What :func:`convert_counts` returns: ``(B, saturated, skipped, not_ready, saturated sensors)``."""
Converted = tuple[Packet, Conversion]
"""A packet with its conversion (:meth:`BinaryDecoder.feed_converted`)."""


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
    r = _core.decode_packet(bytes(segment))
    if len(r) == 2:
        raise PacketError(r[1], r[0])
    seq, t_us, lsb, counts, status = r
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
    sensor_mismatch : int
        Valid packets (or lines) with another sensor count than the stream's
        (a firmware restarted with another configuration, a second board on
        the port, a text header changing ``n_sensors``): dropped, never fatal.
    bad_lsb : int
        Valid packets whose ``lsb_uT`` is not finite and > 0 (zero, NaN,
        negative): dropped, their readings would be wrong.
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
    sensor_mismatch: int = 0
    bad_lsb: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def summary(self) -> str:
        """One line ``key=value ...``."""
        return " ".join(f"{k}={v}" for k, v in self.as_dict().items())


class _Decoder:
    """Shared state of the stream decoders."""

    def __init__(self, counters: Counters) -> None:
        self.counters = counters
        self.locked = False  # produced a frame or a header (used by auto-detection)

    def resync(self) -> None:
        """Forget any partial segment (after a reconnect): the next one may be joined mid-way."""
        raise NotImplementedError

    def feed(self, data: bytes, t_arrival: float) -> list[Packet]:
        raise NotImplementedError


def _as_bytes(data: Any) -> bytes:
    """``data`` (bytes, bytearray, a memoryview of bytes) as bytes; else TypeError (``bytes(5)``
    would be five zero bytes)."""
    return data if type(data) is bytes else memoryview(data).tobytes()


class BinaryDecoder(_Decoder):
    """Binary v1 stream decoder with a bounded buffer (the core's ``BinaryStream``).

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
        self._stream = _core.BinaryStream(packet_size(1) + 1)
        self.max_segment = max_segment

    @property
    def max_segment(self) -> int:
        """Longest run without ``0x00`` kept (bytes); set, it applies from the next byte fed."""
        return int(self._stream.max_segment)

    @max_segment.setter
    def max_segment(self, max_segment: int) -> None:
        if not max_segment >= packet_size(1) + 1:
            raise MagrsError(f"max_segment: must be >= {packet_size(1) + 1} bytes, got {max_segment}")
        self._stream.max_segment = int(max_segment)

    @property
    def buffered(self) -> int:
        """Bytes of a partial segment held (at most ``max_segment``)."""
        return int(self._stream.buffered)

    def resync(self) -> None:
        self._stream.resync()

    def _count(self, sync_discards: int, crc_failures: int, framing_errors: int) -> None:
        if not self.locked:
            self.locked = bool(self._stream.locked)
        if sync_discards or crc_failures or framing_errors:
            c = self.counters
            c.sync_discards += sync_discards
            c.crc_failures += crc_failures
            c.framing_errors += framing_errors

    def feed(self, data: bytes, t_arrival: float = 0.0) -> list[Packet]:
        """Consume bytes; return the packets completed by them (never raises on bad data)."""
        got, sync, crc, framing = self._stream.feed(_as_bytes(data))
        self._count(sync, crc, framing)
        return [Packet(q, t, lsb, c, st, t_arrival) for q, t, lsb, c, st in got]

    def feed_converted(self, data: bytes, t_arrival: float, range_uT: Union[float, np.ndarray]) -> list[Converted]:
        """:meth:`feed` with each packet's counts converted as :func:`convert_counts` does, in the
        same core call: ``(packet, (B, saturated, skipped, not_ready, saturated sensors))`` per packet.
        ``range_uT``: a float, or a float64 (N, 3) array (applied to packets of N sensors only)."""
        got, sync, crc, framing = self._stream.feed(_as_bytes(data), range_uT)
        self._count(sync, crc, framing)
        return [(Packet(r[0], r[1], r[2], r[3], r[4], t_arrival), r[5:]) for r in got]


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
        self._lenient = True  # first segment after (re)open: failures are sync discards
        self._buf = bytearray()
        self._discarding = False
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

    def resync(self) -> None:
        self._buf.clear()
        self._discarding = False
        self._lenient = True

    def _fail(self, kind: str) -> None:
        if self._lenient:
            self.counters.sync_discards += 1
        elif kind == "crc":
            self.counters.crc_failures += 1
        else:
            self.counters.framing_errors += 1
        self._lenient = False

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

    def _header(self, text: str) -> None:
        tok = text[1:].split()
        if tok[:3] != ["magrs", "text", "v1"]:
            return  # a comment
        kv = dict(t.split("=", 1) for t in tok[3:] if "=" in t)
        try:
            self._apply_header(kv)
        except ValueError:
            self._fail("framing")
            return
        self.locked = True
        self._lenient = False

    def _apply_header(self, kv: dict[str, str]) -> None:
        """Take ``n_sensors``, ``units``/``lsb_uT`` and ``checksum`` from a header; ValueError if invalid."""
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

    def _line(self, raw: bytes, t_arrival: float) -> Optional[Packet]:
        if raw.endswith(b"\r"):
            raw = raw[:-1]
        if not raw.strip():
            return None
        if raw[:1] == b"#":
            with contextlib.suppress(UnicodeDecodeError):  # a non-ASCII comment
                self._header(raw.decode("ascii"))
            return None
        if not raw[:1].isdigit():
            self._fail("framing")
            return None
        body = self._checked_body(raw)
        if body is None:
            self._fail("crc")
            return None
        try:
            seq, t_us, counts, status = self._fields(body)
        except (ValueError, OverflowError, UnicodeDecodeError):  # OverflowError: a count >= 2^63
            self._fail("framing")
            return None
        if self.n_sensors is None:
            self.n_sensors = counts.shape[0]
        self.locked = True
        self._lenient = False
        lsb = 1.0 if self.units_uT else self.lsb_uT
        return Packet(seq=seq, t_us=t_us, lsb_uT=lsb, counts=counts, status=status, t_arrival=t_arrival)

    def _checked_body(self, raw: bytes) -> Optional[bytes]:
        """The line without its ``*HH`` checksum; ``None`` when the checksum is wrong, or missing where required."""
        star = raw.rfind(b"*")
        if star < 0:
            return None if self.checksum_required else raw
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
            return None
        self.checksum_required = True
        return body

    def _fields(self, body: bytes) -> tuple[int, int, np.ndarray, np.ndarray]:
        """``seq, t_us, counts (N, 3), status (N,)`` of a data line; ValueError if it does not parse."""
        fields = body.decode("ascii").split(",")
        n = self.n_sensors if self.n_sensors is not None else (len(fields) - 2) // 3
        if n < 1 or len(fields) != 2 + 3 * n:
            raise ValueError("field count")
        seq = int(fields[0])
        t_us = int(fields[1])
        if not (0 <= seq < _U32 and 0 <= t_us < _U32):
            raise ValueError("seq or t_us outside u32")
        vals = fields[2:]
        status = np.full(n, STATUS_READY, dtype=np.uint8)
        counts: np.ndarray = np.zeros((n, 3)) if self.units_uT else np.zeros((n, 3), dtype=np.int64)
        for i in range(n):
            f3 = vals[3 * i : 3 * i + 3]
            if any(v.strip() in ("", "nan", "NaN") for v in f3):
                status[i] = STATUS_SKIPPED
            elif self.units_uT:
                row = [float(v) for v in f3]
                if not all(math.isfinite(v) for v in row):
                    raise ValueError("non-finite value")
                counts[i] = row
            else:
                counts[i] = [int(v) for v in f3]
        return seq, t_us, counts, status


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
    counts: np.ndarray, status: np.ndarray, lsb_uT: float, range_uT: Union[float, np.ndarray]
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
    lsb_uT : float
        Microtesla per count.
    range_uT : float or ndarray of shape (N, 3)
        Full-scale range (uT), per sensor axis where the axes differ (a
        packet whose N differs from the array's is then saturated nowhere
        but at ±32767 counts).

    Returns
    -------
    B : ndarray, shape (N, 3)
        Readings, uT (NaN where skipped).
    saturated : ndarray of bool, shape (N, 3)
    """
    b, sat, _skipped, _not_ready, _saturated = convert_counts(counts, status, lsb_uT, range_uT)
    return b, sat


def convert_counts(
    counts: np.ndarray, status: np.ndarray, lsb_uT: float, range_uT: Union[float, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, int, int, int]:
    """:func:`counts_to_uT` (the core's kernel) with the per-sensor status summary:
    ``(B, saturated, sensors skipped, sensors not ready, sensors saturated)``."""
    c = np.asarray(counts)
    integer = c.dtype.kind in "iub"
    st = np.asarray(status)
    if c.dtype != np.int16 or st.dtype != np.uint8:  # not the decoder's own arrays: checked here
        c, st = _numeric_counts(c, st)
    try:
        lsb = float(lsb_uT)
    except (TypeError, ValueError):
        lsb = math.nan
    if not (math.isfinite(lsb) and lsb > 0.0):
        raise MagrsError(f"lsb_uT: expected a finite number of uT per count > 0, got {lsb_uT!r}")
    if c.ndim != 2 or st.shape != (c.shape[0],):
        raise MagrsError(f"counts, status: expected shapes (N, 3) and (N,), got {c.shape} and {st.shape}")
    return _core.counts_to_uT(c, st, lsb, range_for(range_uT, c.shape), integer=integer)


def _numeric_counts(c: np.ndarray, st: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Counts as int16 or float64 and status bytes as uint8, else a MagrsError naming which."""
    if c.dtype != np.int16:
        if c.dtype.kind not in "iubf":
            raise MagrsError(f"counts: expected numbers, got an array of {c.dtype}")
        c = np.asarray(c, dtype=np.float64)
    if st.dtype != np.uint8:
        if st.dtype.kind not in "iub" or (st.size and (st.min() < 0 or st.max() > 255)):
            got = f"{st.dtype} {st.ravel()[:4].tolist()}"
            raise MagrsError(f"status: expected status bytes (integers 0-255), got {got}")
        st = st.astype(np.uint8)
    return c, st


def range_for(range_uT: Union[float, np.ndarray], shape: tuple[int, ...]) -> Union[float, np.ndarray]:
    """The full-scale range of :func:`counts_to_uT` for counts of ``shape``: a float, or the
    per-component (N, 3) array when it has that shape (else +inf: saturated only at ±32767 counts)."""
    if np.ndim(range_uT) == 0:
        return float(range_uT)  # type: ignore[arg-type]
    if np.shape(range_uT) != shape:
        return math.inf
    return np.asarray(range_uT, dtype=np.float64)


__all__ = [
    "COUNT_LIMIT",
    "HEADER",
    "MAGIC",
    "MAX_LINE",
    "MAX_SEGMENT",
    "PROTOCOLS",
    "STATUS_OVERFLOW",
    "STATUS_READY",
    "STATUS_SKIPPED",
    "VERSION",
    "AutoDecoder",
    "BinaryDecoder",
    "CobsError",
    "Counters",
    "Packet",
    "PacketError",
    "TextDecoder",
    "cobs_decode",
    "cobs_encode",
    "counts_to_uT",
    "crc16_ccitt_false",
    "decode_packet",
    "encode_packet",
    "make_decoder",
    "packet_payload",
    "packet_size",
    "sleep_unless_stopped",
]
