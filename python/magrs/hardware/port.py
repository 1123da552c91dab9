"""The port side of acquisition: bytes to :class:`Frame` objects.

:class:`Acquisition` sits on top of a decoder of :mod:`magrs.hardware.protocol`
(or detects which one the device speaks): it tracks sequence gaps, unwraps
the microcontroller clock, relates it to the host clock (:class:`ClockSync`)
and converts counts to microtesla with saturation and missing-data flags.
:class:`SerialReader` opens a port with :func:`serial.serial_for_url`
(``/dev/tty*``, ``loop://``, ``socket://``), handles stalls, losses and
reconnects, and yields frames.
"""

from __future__ import annotations

import contextlib
import math
import select
import sys
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Optional, Union

import numpy as np

from ..errors import MagrsError
from ..rig import Rig
from .protocol import (
    _HALF,
    _U32,
    PROTOCOLS,
    AutoDecoder,
    BinaryDecoder,
    Conversion,
    Counters,
    Packet,
    StopFlag,
    convert_counts,
    make_decoder,
    sleep_unless_stopped,
)

_UNRESOLVED = object()  # Acquisition._ranges_of before range_uT was first resolved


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
        cur = self._cur
        # inside the current window (written as the window test, so that a time at the
        # window's end rounds the same way: t - start < window, not t < start + window)
        if cur is not None and not (t_mcu - self._cur_start >= self.window_s or t_mcu < self._cur_start):
            if o < cur[1]:  # the common case: a new minimum of the current window
                self._cur = cur = (t_mcu, o)
                if not self._mins:
                    self._t_ref, self.offset_s = cur
            return
        if cur is not None:  # the window is complete (or the clock went back)
            self._mins.append(cur)
            self._fit()
        self._cur = cur = (t_mcu, o)
        self._cur_start = t_mcu
        if not self._mins:  # no full window yet: the running minimum, no drift
            self._t_ref, self.offset_s = cur

    def _fit(self) -> None:
        """The straight line through the windows' minima (least squares, about their mean time)."""
        if len(self._mins) == 1:
            self._t_ref, self.offset_s = self._mins[0]
            self.drift = 0.0
            return
        to = np.array(self._mins)  # (W, 2): MCU time, offset
        t = to[:, 0] - to[:, 0].mean()
        o = to[:, 1]
        tt = float(t @ t)
        self.drift = float(t @ (o - o.mean())) / tt if tt > 0.0 else 0.0
        self._t_ref = float(to[:, 0].mean())
        self.offset_s = float(o.mean())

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
    n_saturated : int, optional
        Sensors with a saturated component (None: not counted).
    """

    seq: int
    t: float
    B: np.ndarray
    saturated: np.ndarray
    t_arrival: float
    t_host: float
    packet: Packet
    n_saturated: Optional[int] = None


class Acquisition:
    """Bytes in, frames out: decoding, sequence and clock tracking, unit conversion.

    Parameters
    ----------
    protocol : str
        ``"auto"`` (detect), ``"binary"`` or ``"text"``.
    range_uT : float or ndarray of shape (N, 3)
        Full-scale range (saturation level), uT; per sensor axis for a rig
        whose axes differ (``Rig.range_uT_axes``).
    lsb_uT : float
        Counts-to-uT for text lines before a header gives it.
    n_sensors : int, optional
        Sensors per frame of the stream (the rig's); default: the first
        frame decides. A packet or line with another count is dropped and
        counted in ``sensor_mismatch`` (never fatal), one whose ``lsb_uT``
        is not finite and > 0 in ``bad_lsb``.
    counters : Counters, optional
        Shared counters (default: new ones).
    """

    def __init__(
        self,
        protocol: str = "auto",
        *,
        range_uT: Union[float, np.ndarray] = 800.0,
        lsb_uT: float = 100.0 / 3000.0,
        n_sensors: Optional[int] = None,
        counters: Optional[Counters] = None,
    ) -> None:
        rng = np.asarray(range_uT, dtype=np.float64)
        if rng.ndim not in (0, 2) or (rng.ndim == 2 and rng.shape[1] != 3) or not np.all(np.isfinite(rng) & (rng > 0)):
            raise MagrsError(f"range_uT: must be finite and > 0 (a float or (N, 3)), got {range_uT!r}")
        self.counters = counters if counters is not None else Counters()
        self.decoder = make_decoder(protocol, self.counters, lsb_uT=lsb_uT, n_sensors=n_sensors)
        self.range_uT: Union[float, np.ndarray] = float(rng) if rng.ndim == 0 else rng
        self.n_sensors = n_sensors
        self.mismatch_n: Optional[int] = None
        """Sensor count of the last packet dropped for another sensor count."""
        self.clock = ClockSync()
        self._range: Union[float, np.ndarray] = math.inf  # range_uT as the stream converter takes it
        self._ranges_of: Any = _UNRESOLVED  # the range_uT it was resolved from (none yet: not None, a value)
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
        return the frames they complete. Never raises on bad bytes (any bytes-like
        object: bytes, bytearray, memoryview); anything else is a MagrsError."""
        ta = time.perf_counter() if t_arrival is None else t_arrival
        if not isinstance(data, (bytes, bytearray)):
            try:
                view = memoryview(data)  # a memoryview, an array of bytes (not an int)
            except (TypeError, ValueError):
                raise MagrsError(f"data: expected bytes, got {type(data).__name__}") from None
            if view.itemsize != 1:
                raise MagrsError(f"data: expected bytes, got a buffer of {view.itemsize}-byte items")
            data = view.tobytes()
        self.counters.bytes += len(data)
        d = self.decoder
        if isinstance(d, AutoDecoder) and d.chosen is not None:
            d = d.chosen
        if isinstance(d, BinaryDecoder):  # decoded and converted in one core call
            return [self._framed(p, conv) for p, conv in d.feed_converted(data, ta, self._range_arg()) if self._fits(p)]
        return [self._frame(p) for p in d.feed(data, ta) if self._fits(p)]

    def _range_arg(self) -> Union[float, np.ndarray]:
        """``range_uT`` as the core's stream converter takes it: a float, or a float64 (N, 3)
        array (else +inf: saturated only at ±32767 counts, as :func:`range_for`)."""
        if self._ranges_of is not self.range_uT:  # range_uT was replaced: resolve it again
            r = self.range_uT
            if np.ndim(r) == 0:
                self._range = float(r)  # type: ignore[arg-type]
            elif np.ndim(r) == 2 and np.shape(r)[1] == 3:
                self._range = np.require(r, np.float64, ["C", "A"])  # C order and aligned: the core reads it so
            else:
                self._range = math.inf
            self._ranges_of = r
        return self._range

    def _fits(self, p: Packet) -> bool:
        """Whether a decoded packet fits the stream (its sensor count, a usable LSB); else it is counted."""
        if not (math.isfinite(p.lsb_uT) and p.lsb_uT > 0):
            self.counters.bad_lsb += 1
            return False
        n = len(p.status)  # p.n_sensors, without the property's call
        if self.n_sensors is None:
            self.n_sensors = n
        elif n != self.n_sensors:
            self.counters.sensor_mismatch += 1
            self.mismatch_n = n
            return False
        return True

    def _frame(self, p: Packet) -> Frame:
        """A packet of another decoder than the binary stream's, converted here."""
        return self._framed(p, convert_counts(p.counts, p.status, p.lsb_uT, self.range_uT))

    def _framed(self, p: Packet, conv: Conversion) -> Frame:
        """The frame of a packet that fits and its conversion: sequence, clock and status counts."""
        c = self.counters
        c.frames += 1
        seq, t_us = p.seq, p.t_us
        if self._last_seq is not None:
            d = (seq - self._last_seq) % _U32
            if d != 1:
                self._gap(d)
        self._last_seq = seq
        if self._last_raw_t is None:
            self._t_unwrapped = t_us
        else:
            dt = (t_us - self._last_raw_t) % _U32
            self._t_unwrapped += dt if dt < _HALF else dt - _U32
        self._last_raw_t = t_us
        t = self._t_unwrapped * 1e-6
        clock = self.clock
        clock.update(t, p.t_arrival + self._wall_minus_perf)
        b, sat, skipped, not_ready, saturated = conv
        if skipped or not_ready or saturated:
            c.skipped += skipped
            c.not_ready += not_ready
            c.saturated += saturated
        return Frame(p.seq, t, b, sat, p.t_arrival, clock.host_time(t), p, saturated)

    def _gap(self, d: int) -> None:
        """A step of ``d`` (mod 2^32, not 1) in ``seq``: a device restart, or lost frames."""
        c = self.counters
        if d == 0 or d >= _HALF:
            c.seq_resets += 1
            self.clock = ClockSync()  # a restarted device restarts its clock too
        else:
            c.lost_frames += d - 1
            c.sequence_gaps += 1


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
    busy_poll : bool
        Wait for bytes by polling without sleeping (up to ``timeout`` per :meth:`read`):
        lower packet-to-pose latency where the process would otherwise wake on a cold
        CPU, at the cost of one core kept busy. Ports with a file descriptor only.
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
        busy_poll: bool = False,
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
            range_uT=r.sensor.range_uT if r.uniform_sensors else r.range_uT_axes,
            lsb_uT=r.sensor.lsb_uT,
            n_sensors=r.n_sensors if rig is not None else None,
        )
        self.counters = self.acq.counters
        self.baudrate = int(baudrate)
        self.timeout = float(timeout)
        self.busy_poll = bool(busy_poll)
        self.stall_timeout = stall_timeout
        self.reconnect = bool(reconnect)
        self.reconnect_timeout = reconnect_timeout
        self._stop = StopFlag()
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
                ready = self._readable(self._fd)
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

    def _readable(self, fd: int) -> bool:
        """Whether ``fd`` has bytes within ``timeout`` (polled without sleeping with ``busy_poll``)."""
        if not self.busy_poll:
            return bool(select.select([fd], [], [], self.timeout)[0])
        t_end = time.perf_counter() + self.timeout
        while not select.select([fd], [], [], 0.0)[0]:
            if time.perf_counter() >= t_end:
                return False
        return True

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
                sleep_unless_stopped(self._stop, delay)
                delay = min(2.0, delay * 2)
                continue
            self.counters.reconnects += 1
            self.acq.resync()
            self._last_data = time.perf_counter()
            print(f"magrs: serial port {self.url}: {why}; reconnected", file=sys.stderr, flush=True)
            return


__all__ = ["Acquisition", "ClockSync", "Frame", "SerialPortError", "SerialReader"]
