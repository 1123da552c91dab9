"""A microcontroller emulator: simulated sensor frames on the wire, with faults.

:class:`Emulator` plays the firmware of a magnetometer array: it moves a
magnet along a trajectory, computes the readings with :func:`magrs.simulate`
(plus the sensor noise), quantises them to counts with the rig's LSB, clips
them to the range with overflow flags, and streams binary v1 packets
(``docs/formats.md`` section 2) or text v1 lines (``docs/serial.md``) paced on a
deadline schedule. It backs ``magrs emulate``.

Fault injection is designed so that every injected fault is exactly one
counted event of :class:`magrs.hardware.protocol.Counters` (the mapping is in
``docs/serial.md``): at most one corruption per packet, never on the first
packet (nor on the last one when the frame count is known), garbage only
between packets and terminated by its own delimiter. :class:`EmulatorReport`
says what was injected and which counters a reader that heard the whole
stream must show (:meth:`EmulatorReport.expected_counters`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Optional, Union

import numpy as np

from .._validate import int_option
from ..errors import MagrsError
from ..physics.simulation import rig_magnets, simulate
from ..rig import Rig
from .protocol import (
    STATUS_OVERFLOW,
    STATUS_READY,
    STATUS_SKIPPED,
    StopFlag,
    cobs_encode,
    packet_payload,
    sleep_unless_stopped,
)

TRAJECTORIES = ("circle", "random-walk", "static")
"""Trajectories of :class:`Emulator`."""

CIRCLE_RADIUS_MM = 82.5
"""Radius of the ``circle`` trajectory (the seed paper's), mm."""
CIRCLE_Z_MM = 100.0
"""Height of the ``circle`` trajectory, mm."""
STATIC_SPACING_MM = 60.0
"""Spacing of K > 1 magnets along x on the ``static`` trajectory, mm."""


def _packet_scale(rig: Rig) -> tuple[float, np.ndarray]:
    """The packets' one LSB and each sensor axis's rail in counts (docs/serial.md).

    A rig whose axes differ (MLX90393) sends counts scaled to one LSB
    (FORMAT section 2): the finest axis LSB, coarsened just enough that the
    widest range fits int16.
    """
    lsb = float(np.min(rig.lsb_uT_axes))
    widest = float(np.max(rig.range_uT_axes))
    if rig.uniform_sensors:
        if round(widest / lsb) > 32767:
            raise MagrsError(f"rig: range {widest} uT is {round(widest / lsb)} counts of {lsb} uT, beyond int16")
    else:
        lsb = max(lsb, widest / 32767.0)
    return lsb, np.rint(rig.range_uT_axes / lsb)


@dataclass
class Faults:
    """Fault injection rates (probabilities per packet).

    Attributes
    ----------
    bit_flips : float
        Flip one bit of the packet after its first 4 bytes (binary: seq..crc,
        always a CRC failure) or of the line body after its first character
        (text: always a checksum failure).
    drop_bytes : float
        Binary: remove ``1 + L // 254`` bytes (L = packet length; one byte
        below 254) of the COBS-encoded packet after its first 5 bytes (always
        a framing error: the decoded length falls short). Text: remove one
        body byte after the first (a checksum failure).
    truncate : float
        Cut the packet short (binary: keep 1..L encoded bytes, a framing
        error) or the line before its checksum (text: a checksum failure).
    garbage : float
        After the packet, a burst of 1-300 (one in ten: 2100-4000) random
        bytes ending in its own delimiter (binary: never ``0x00`` inside,
        never decodable as magic ``MG``; text: first byte >= 0x80, no
        newline inside): always one framing error.
    seq_jump : float
        Advance ``seq`` by 1-100 extra before the packet (that many lost frames).
    seed : int, optional
        Random source of the injection (independent of the readings' seed).
    """

    bit_flips: float = 0.0
    drop_bytes: float = 0.0
    truncate: float = 0.0
    garbage: float = 0.0
    seq_jump: float = 0.0
    seed: Optional[int] = None

    def validate(self) -> None:
        for k in ("bit_flips", "drop_bytes", "truncate", "garbage", "seq_jump"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise MagrsError(f"faults.{k}: a probability in [0, 1], got {v!r}")
        if self.bit_flips + self.drop_bytes + self.truncate > 1.0:
            raise MagrsError(
                "faults: bit_flips + drop_bytes + truncate must be <= 1 (at most one corruption per packet), "
                f"got {self.bit_flips + self.drop_bytes + self.truncate:g}"
            )

    @property
    def any(self) -> bool:
        return any((self.bit_flips, self.drop_bytes, self.truncate, self.garbage, self.seq_jump))


@dataclass
class EmittedFrame:
    """One frame as the emulated firmware produced it (before any fault).

    Attributes
    ----------
    index : int
        Frame number since the start (0, 1, ...).
    seq, t_us : int
        Wire values (u32).
    counts : ndarray of int16, shape (N, 3)
    status : ndarray of uint8, shape (N,)
    pose : ndarray, shape (6,), or (K, 6) for K > 1 magnets
        True magnet pose(s) (mm, unit axis), in the order of the emulator's magnets.
    """

    index: int
    seq: int
    t_us: int
    counts: np.ndarray
    status: np.ndarray
    pose: np.ndarray


@dataclass
class EmulatorReport:
    """What the emulator sent and injected.

    ``intact_seqs`` lists the seq of every packet delivered uncorrupted, in order.
    """

    protocol: str = "binary"
    packets: int = 0
    intact: int = 0
    bytes: int = 0
    bit_flips: int = 0
    drop_bytes: int = 0
    truncated: int = 0
    garbage_bursts: int = 0
    garbage_bytes: int = 0
    seq_jumps: int = 0
    jumped_seqs: int = 0
    unheard: int = 0
    saturated: int = 0
    skipped: int = 0
    late_rebases: int = 0
    elapsed_s: float = 0.0
    intact_seqs: list[int] = field(default_factory=list)

    @property
    def rate_hz(self) -> float:
        """Achieved packet rate (written or unheard) over the run, Hz."""
        n = self.packets + self.unheard
        return (n - 1) / self.elapsed_s if self.elapsed_s > 0 and n > 1 else math.nan

    def expected_counters(self) -> dict[str, int]:
        """The :class:`magrs.hardware.protocol.Counters` values of a reader that read
        everything written, from the first byte."""
        lost = gaps = 0
        s = self.intact_seqs
        for a, b in zip(s, s[1:]):
            d = (b - a) % (1 << 32)
            if d > 1:
                lost += d - 1
                gaps += 1
        if self.protocol == "binary":
            crc, framing = self.bit_flips, self.drop_bytes + self.truncated + self.garbage_bursts
        else:
            crc, framing = self.bit_flips + self.drop_bytes + self.truncated, self.garbage_bursts
        return {
            "bytes": self.bytes,
            "frames": self.intact,
            "crc_failures": crc,
            "framing_errors": framing,
            "lost_frames": lost,
            "sequence_gaps": gaps,
            "seq_resets": 0,
            "saturated": self.saturated,
            "skipped": self.skipped,
            "sync_discards": 0,
        }

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        del d["intact_seqs"]
        d["rate_hz"] = self.rate_hz
        d["expected_counters"] = self.expected_counters()
        return d


class Emulator:
    """Emulated microcontroller firmware streaming a magnetometer array.

    Parameters
    ----------
    rig : Rig
        Sensor positions, magnet, noise, LSB and range.
    trajectory : str
        ``"circle"`` (radius 82.5 mm at z = 100 mm, axis up, one turn per
        ``period_s``), ``"random-walk"`` (smooth random motion inside the
        workspace, wandering axis) or ``"static"`` (centre of the array at
        z = 100 mm, axis up).
    rate_hz : float
        Frame rate.
    seed : int, optional
        Random source of the trajectory, the noise and skipped sensors.
    protocol : str
        ``"binary"`` or ``"text"``.
    model : str
        Source model passed to :func:`magrs.simulate`.
    noise_uT : float, optional
        Noise sigma (default: ``rig.sensor.noise_uT``; 0: noise-free).
    faults : Faults, optional
    skip : float
        Probability that a sensor reading is marked skipped.
    seq_start, t_start_us : int
        First ``seq`` and clock value (test the u32 wrap).
    clock_ppm : float
        MCU clock rate error: ``t_us`` runs ``1 + clock_ppm·1e-6`` times host time.
    period_s : float
        Period of the ``circle`` trajectory, s.
    magnets : int, optional
        K magnets at once (docs/multi.md): ``rig.magnets`` when the rig lists
        K, else K copies of ``rig.magnet`` (default: the rig's count). The
        frames are the K fields summed; :attr:`EmittedFrame.pose` is then
        (K, 6). Paths (:func:`trajectory_poses`): ``circle``, magnet j a
        phase ``2 pi j / K`` ahead at its own height (the workspace's z range
        cut in K slices; as ``magrs simulate trajectory --magnets K``);
        ``static``, the magnets 60 mm apart along x at z = 100 mm;
        ``random-walk``, one walk per magnet from those places.
    """

    def __init__(
        self,
        rig: Rig,
        *,
        trajectory: str = "circle",
        rate_hz: float = 200.0,
        seed: Optional[int] = 0,
        protocol: str = "binary",
        model: str = "dipole",
        noise_uT: Optional[float] = None,
        faults: Optional[Faults] = None,
        skip: float = 0.0,
        seq_start: int = 0,
        t_start_us: int = 0,
        clock_ppm: float = 0.0,
        period_s: float = 4.0,
        magnets: Optional[int] = None,
    ) -> None:
        if trajectory not in TRAJECTORIES:
            raise MagrsError(f"trajectory: expected one of {', '.join(TRAJECTORIES)}, got {trajectory!r}")
        if protocol not in ("binary", "text"):
            raise MagrsError(f"protocol: expected 'binary' or 'text', got {protocol!r}")
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 100_000):
            raise MagrsError(f"rate_hz: must be in (0, 100000], got {rate_hz!r}")
        if not 0.0 <= skip <= 1.0:
            raise MagrsError(f"skip: a probability in [0, 1], got {skip!r}")
        if rig.n_sensors > 255:
            raise MagrsError(f"rig: the wire protocol carries at most 255 sensors, this rig has {rig.n_sensors}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise MagrsError(f"period_s: must be finite and > 0, got {period_s!r}")
        if not (math.isfinite(clock_ppm) and abs(clock_ppm) <= 1e5):
            raise MagrsError(f"clock_ppm: must be finite, within +-100000 ppm, got {clock_ppm!r}")
        self.rig = rig
        self.n_magnets = len(rig.magnets) if magnets is None else int_option("magnets", magnets, lo=1, hi=8)
        self._sim_rig = rig
        if len(rig.magnets) not in (1, self.n_magnets):
            raise MagrsError(f"magnets: {self.n_magnets} asked, the rig lists {len(rig.magnets)} magnets (rig.magnets)")
        if self.n_magnets > 1:
            self._sim_rig = dataclasses.replace(rig, magnets=rig_magnets(rig, self.n_magnets))
        self.trajectory = trajectory
        self.rate_hz = float(rate_hz)
        self.protocol = protocol
        self.model = model
        self.noise_uT = rig.sensor.noise_uT if noise_uT is None else float(noise_uT)
        if not (math.isfinite(self.noise_uT) and self.noise_uT >= 0):
            raise MagrsError(f"noise_uT: must be finite and >= 0, got {noise_uT!r}")
        self.faults = faults or Faults()
        self.faults.validate()
        self.skip = float(skip)
        self.seq_start = int(seq_start) % (1 << 32)
        self.t_start_us = int(t_start_us) % (1 << 32)
        self.clock_ppm = float(clock_ppm)
        self.period_s = float(period_s)
        self.lsb_uT, self.range_counts = _packet_scale(rig)
        self._rng = np.random.default_rng(seed)
        self._frng = np.random.default_rng(self.faults.seed)
        self.report = EmulatorReport(protocol=protocol)
        # trajectory state: one random walk per magnet
        k = self.n_magnets
        self._walk_pos = trajectory_poses(self._sim_rig, "static", np.zeros(1), k)[0].reshape(k, 6)[:, :3].copy()
        self._walk_vel = np.zeros((k, 3))
        self._walk_axis = np.tile([0.0, 0.0, 1.0], (k, 1))
        self._seq_extra = 0
        # the simulation needs the magnet's body for exact models later: pass the model name through
        self._simulate(self._poses(0, 1, advance=False), noise=False)

    # ------------------------------------------------------------ readings
    def _simulate(self, poses: np.ndarray, noise: Any) -> np.ndarray:
        """Readings (T, N, 3) uT of poses (T, 6) or (T, K, 6) (the K fields summed)."""
        return simulate(self._sim_rig, poses, model=self.model, noise=noise, rng=self._rng)

    def _poses(self, k0: int, n: int, advance: bool = True) -> np.ndarray:
        """True poses of frames ``k0 .. k0 + n - 1``: (n, 6), or (n, K, 6) for K > 1 magnets."""
        if self.trajectory != "random-walk":
            return trajectory_poses(self._sim_rig, self.trajectory, (k0 + np.arange(n)) / self.rate_hz,
                                    self.n_magnets, period_s=self.period_s)  # fmt: skip
        k = self.n_magnets
        if not advance:
            out0 = np.concatenate([self._walk_pos, self._walk_axis], axis=1)
            return out0[None] if k > 1 else out0
        # random walk: an Ornstein-Uhlenbeck velocity (~60 mm/s), reflected at the workspace walls
        assert self.rig.workspace is not None  # always set by Rig
        lo, hi = self.rig.workspace.as_array()
        dt = 1.0 / self.rate_hz
        out = np.empty((n, k, 6))
        for i in range(n):
            self._walk_vel += -2.0 * self._walk_vel * dt + 60.0 * 2.0 * math.sqrt(dt) * self._rng.normal(size=(k, 3))
            p = self._walk_pos + self._walk_vel * dt
            wall = (p < lo) | (p > hi)
            self._walk_vel[wall] = -self._walk_vel[wall]
            p = np.clip(p, lo, hi)
            self._walk_pos = p
            ax = self._walk_axis + 0.5 * math.sqrt(dt) * self._rng.normal(size=(k, 3))
            ax[:, 2] = np.maximum(ax[:, 2], 0.2)  # keep the north pole roughly up, like a hand-held magnet
            self._walk_axis = ax / np.linalg.norm(ax, axis=1, keepdims=True)
            out[i, :, :3] = p
            out[i, :, 3:] = self._walk_axis
        return out if k > 1 else out[:, 0]

    def frames(self) -> Iterator[EmittedFrame]:
        """The endless stream of frames (without faults, except seq jumps)."""
        n = self.rig.n_sensors
        k = 0
        chunk = max(1, min(1024, int(self.rate_hz)))
        rc = self.range_counts
        while True:
            poses = self._poses(k, chunk)
            b = self._simulate(poses, self.noise_uT)
            counts = np.rint(b / self.lsb_uT)
            over = np.abs(counts) >= rc  # rc (N, 3): each sensor axis saturates at its own range
            counts = np.clip(counts, -rc, rc).astype(np.int16)
            status = np.where(over.any(axis=2), STATUS_READY | STATUS_OVERFLOW, STATUS_READY).astype(np.uint8)
            if self.skip > 0:
                sk = self._rng.random((chunk, n)) < self.skip
                status[sk] = STATUS_SKIPPED
                counts[sk] = 0
            for i in range(chunk):
                idx = k + i
                t_us = self.t_start_us + round(idx / self.rate_hz * 1e6 * (1.0 + self.clock_ppm * 1e-6))
                yield EmittedFrame(
                    index=idx,
                    seq=(self.seq_start + idx + self._seq_extra) % (1 << 32),
                    t_us=t_us % (1 << 32),
                    counts=counts[i],
                    status=status[i],
                    pose=poses[i],
                )
            k += chunk

    # ---------------------------------------------------------------- wire
    def header(self) -> bytes:
        """The text protocol's header line."""
        return f"# magrs text v1 n_sensors={self.rig.n_sensors} lsb_uT={self.lsb_uT!r} checksum=xor8\r\n".encode()

    def _text_line(self, f: EmittedFrame) -> tuple[bytes, bytes]:
        parts = [str(f.seq), str(f.t_us)]
        for i in range(f.counts.shape[0]):
            if f.status[i] & STATUS_SKIPPED:
                parts += ["", "", ""]
            else:
                parts += [str(int(v)) for v in f.counts[i]]
        body = ",".join(parts).encode()
        x = 0
        for c in body:
            x ^= c
        return body, f"*{x:02X}\r\n".encode()

    def wire(self, f: EmittedFrame, *, protect: bool = False) -> bytes:
        """The bytes of one frame on the wire, with at most one corruption and
        possibly a garbage burst after it; updates :attr:`report`.

        Parameters
        ----------
        f : EmittedFrame
        protect : bool
            Inject nothing into this frame (the first and the last).
        """
        fl = self.faults
        kind = self._pick_fault(protect)
        out = self._binary_wire(f, kind) if self.protocol == "binary" else self._text_wire(f, kind)
        self._count(f, kind)
        if not protect and fl.garbage and self._frng.random() < fl.garbage:
            out += self._garbage()
        self.report.packets += 1
        return out

    def _pick_fault(self, protect: bool) -> Optional[str]:
        """``"bit_flip"``, ``"drop_bytes"``, ``"truncate"`` or ``None`` (one draw per packet)."""
        fl = self.faults
        u = self._frng.random() if fl.any and not protect else 2.0
        if u < fl.bit_flips:
            return "bit_flip"
        if u < fl.bit_flips + fl.drop_bytes:
            return "drop_bytes"
        if u < fl.bit_flips + fl.drop_bytes + fl.truncate:
            return "truncate"
        return None

    def _binary_wire(self, f: EmittedFrame, kind: Optional[str]) -> bytes:
        rng = self._frng
        payload = packet_payload(f.seq, f.t_us, self.lsb_uT, f.counts, f.status)
        if kind == "bit_flip":
            buf = bytearray(payload)
            i = int(rng.integers(4, len(buf)))
            buf[i] ^= 1 << int(rng.integers(0, 8))
            return cobs_encode(bytes(buf)) + b"\x00"
        enc = cobs_encode(payload)
        if kind == "drop_bytes":
            k = 1 + len(payload) // 254
            drop = set(rng.choice(np.arange(5, len(enc)), size=k, replace=False).tolist())
            enc = bytes(b for j, b in enumerate(enc) if j not in drop)
        elif kind == "truncate":
            enc = enc[: int(rng.integers(1, len(payload) + 1))]
        return enc + b"\x00"

    def _text_wire(self, f: EmittedFrame, kind: Optional[str]) -> bytes:
        rng = self._frng
        body, tail = self._text_line(f)
        if kind == "bit_flip":
            buf = bytearray(body)
            buf[int(rng.integers(1, len(buf)))] ^= 1 << int(rng.integers(0, 8))
            return bytes(buf) + tail
        if kind == "drop_bytes":
            j = int(rng.integers(1, len(body)))
            return body[:j] + body[j + 1 :] + tail
        if kind == "truncate":
            return body[: int(rng.integers(1, len(body)))] + b"\r\n"
        return body + tail

    def _count(self, f: EmittedFrame, kind: Optional[str]) -> None:
        r = self.report
        if kind == "bit_flip":
            r.bit_flips += 1
        elif kind == "drop_bytes":
            r.drop_bytes += 1
        elif kind == "truncate":
            r.truncated += 1
        else:
            r.intact += 1
            r.intact_seqs.append(f.seq)
            r.saturated += int(((f.status & STATUS_OVERFLOW) != 0).sum())
            r.skipped += int(((f.status & STATUS_SKIPPED) != 0).sum())

    def _garbage(self) -> bytes:
        rng = self._frng
        n = int(rng.integers(2100, 4001)) if rng.random() < 0.1 else int(rng.integers(1, 301))
        g = bytearray(rng.integers(1, 256, size=n, dtype=np.uint8).tobytes())
        if self.protocol == "binary":
            if n >= 3 and g[0] >= 3 and g[1:3] == b"MG":
                g[1] = 0x01  # never decodable as the magic
            g += b"\x00"
        else:
            g = bytearray(b if b != 0x0A else 0x0B for b in g)
            g[0] = int(rng.integers(0x80, 0x100))
            g += b"\n"
        self.report.garbage_bursts += 1
        self.report.garbage_bytes += len(g)
        return bytes(g)

    def packets(self, n: int) -> list[tuple[EmittedFrame, bytes]]:
        """``n`` frames with their wire bytes, unpaced (what :meth:`stream` would write)."""
        data: list[bytes] = []
        emitted: list[EmittedFrame] = []
        self.stream(data.append, frames=n, realtime=False, on_frame=lambda f, _ok: emitted.append(f))
        return list(zip(emitted, data))

    def _maybe_jump(self, last: bool) -> None:
        fl = self.faults
        if fl.seq_jump and not last and self._frng.random() < fl.seq_jump:
            k = int(self._frng.integers(1, 101))
            self._seq_extra += k
            self.report.seq_jumps += 1
            self.report.jumped_seqs += k

    # -------------------------------------------------------------- stream
    def stream(
        self,
        write: Callable[[bytes], Any],
        *,
        frames: Optional[int] = None,
        seconds: Optional[float] = None,
        realtime: bool = True,
        stop: Optional[threading.Event] = None,
        connected: Optional[Callable[[], bool]] = None,
        on_frame: Optional[Callable[[EmittedFrame, bool], None]] = None,
        fault_log: Optional[IO[str]] = None,
    ) -> EmulatorReport:
        """Stream frames through ``write`` on a deadline schedule.

        Parameters
        ----------
        write : callable
            Called with each frame's bytes (a blocking write).
        frames, seconds : optional
            Stop after this many frames / this long (s); default: until ``stop``.
        realtime : bool
            Pace at ``rate_hz`` (frame k due at ``t0 + k / rate_hz``; more than
            1 s behind, the schedule is re-based instead of bursting). ``False``:
            as fast as ``write`` takes them.
        stop : threading.Event, optional
            Set it to end the stream.
        connected : callable, optional
            While it returns ``False`` nobody listens: frames are generated
            (``seq`` advances) but not written, counted as ``unheard``.
        on_frame : callable, optional
            Called with each (:class:`EmittedFrame`, intact) after writing.
        fault_log : text stream, optional
            One JSON line per injected fault.

        Returns
        -------
        EmulatorReport
        """
        if frames is not None and frames < 1:
            raise MagrsError(f"frames: must be >= 1, got {frames}")
        if seconds is not None and not seconds > 0:
            raise MagrsError(f"seconds: must be > 0, got {seconds!r}")
        if frames is None and seconds is not None:
            frames = max(1, round(seconds * self.rate_hz))
        ev = stop or StopFlag()
        r = self.report
        it = self.frames()
        t0 = time.perf_counter()
        pace = _Schedule(self.rate_hz, ev, r, t0) if realtime else None
        k = 0
        first_heard = True  # the first frame a (re)connected reader hears is never corrupted
        while not ev.is_set() and (frames is None or k < frames):
            if pace is not None and not pace.wait(k):
                break
            last = frames is not None and k == frames - 1
            if k > 0:
                self._maybe_jump(last)
            f = next(it)
            k += 1
            if connected is not None and not connected():
                r.unheard += 1
                first_heard = True
                continue
            data, intact = self._framed(f, first_heard=first_heard, last=last, fault_log=fault_log)
            first_heard = False
            write(data)
            r.bytes += len(data)
            if on_frame is not None:
                on_frame(f, intact)
        r.elapsed_s = time.perf_counter() - (pace.t0 if pace is not None else t0)  # from the re-based start
        return r

    def _framed(
        self, f: EmittedFrame, *, first_heard: bool, last: bool, fault_log: Optional[IO[str]]
    ) -> tuple[bytes, bool]:
        """The bytes :meth:`stream` writes for ``f`` (text: a header first, then once a second) and
        whether it went out intact; each injected fault is logged to ``fault_log``."""
        r = self.report
        before = (r.bit_flips, r.drop_bytes, r.truncated, r.garbage_bursts)
        data = self.wire(f, protect=first_heard or last)
        if self.protocol == "text" and (first_heard or f.index % max(1, round(self.rate_hz)) == 0):
            data = self.header() + data  # first, then once a second for late listeners
        after = (r.bit_flips, r.drop_bytes, r.truncated, r.garbage_bursts)
        if fault_log is not None:
            for name, a, b in zip(("bit_flip", "drop_bytes", "truncate", "garbage"), before, after):
                if b > a:
                    fault_log.write(json.dumps({"seq": f.seq, "index": f.index, "fault": name}) + "\n")
            fault_log.flush()
        return data, after[:3] == before[:3]


class _Schedule:
    """Deadline pacing: frame k is due at ``t0 + k / rate_hz``; more than 1 s
    behind, the schedule is re-based (counted in ``report.late_rebases``) instead of bursting."""

    def __init__(self, rate_hz: float, stop: threading.Event, report: EmulatorReport, t0: float) -> None:
        self.period = 1.0 / rate_hz
        self.stop = stop
        self.report = report
        self.t0 = t0

    def wait(self, k: int) -> bool:
        """Sleep until frame ``k`` is due; ``False`` when stopped meanwhile."""
        due = self.t0 + k * self.period
        now = time.perf_counter()
        if now < due:
            return not sleep_unless_stopped(self.stop, due - now)
        if now - due > 1.0:
            self.t0 = now - k * self.period
            self.report.late_rebases += 1
        return True


# ------------------------------------------------------------------- ports
class PtyPort:
    """The master side of a new pseudo-terminal; its slave path is :attr:`name`.

    The slave is put in raw mode and closed here, so :meth:`connected` tells
    whether a reader holds it open (the master sees ``POLLHUP`` otherwise).
    The master is non-blocking: :meth:`write` waits for room in slices of
    50 ms and gives up once ``stop`` is set or the reader has gone.
    """

    def __init__(self, stop: Optional[threading.Event] = None) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(self.master, False)  # a reader that stops reading must not hang :meth:`write`
        self.stop = stop
        self._poll = select.poll()
        self._poll.register(self.master, select.POLLHUP)
        self._out = select.poll()
        self._out.register(self.master, select.POLLOUT)

    def connected(self) -> bool:
        """A reader has the slave open."""
        return not any(ev & select.POLLHUP for _, ev in self._poll.poll(0))

    def wait_connected(self, stop: threading.Event, settle_s: float = 0.1) -> bool:
        """Block until a reader opens the slave (then ``settle_s`` more, for its
        input flush on open); ``False`` if stopped first."""
        while not stop.is_set():
            if self.connected():
                return not sleep_unless_stopped(stop, settle_s)
            sleep_unless_stopped(stop, 0.02)
        return False

    def write(self, data: bytes) -> None:
        """Write all of ``data``, waiting while the reader's buffer is full; gives up (the rest
        is dropped) once :attr:`stop` is set or the reader closes the port, so a reader that
        holds the port open without reading cannot keep the emulator from stopping."""
        view = memoryview(data)
        while view:
            try:
                view = view[os.write(self.master, view) :]
            except BlockingIOError:
                if (self.stop is not None and self.stop.is_set()) or not self.connected():
                    return
                self._out.poll(50)  # ms

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.master)


def trajectory_poses(rig: Rig, trajectory: str, t_s: np.ndarray, k: int = 1, *, period_s: float = 4.0) -> np.ndarray:
    """True poses of the ``circle`` and ``static`` paths of :class:`Emulator` at times ``t_s`` (T,) s.

    One magnet: (T, 6), the circle of radius 82.5 mm at z = 100 mm (axis up,
    one turn per ``period_s``), or the array's centre at z = 100 mm. K > 1
    magnets: (T, K, 6); on the circle, magnet j is a phase ``2 pi j / K``
    ahead, at height ``z_lo + (z_hi - z_lo) (j + 0.5) / K`` of the rig's
    workspace (as ``magrs simulate trajectory --magnets K``); static, the
    magnets 60 mm apart along x, centred, at z = 100 mm. Axes up.

    A stream without seq jumps has frame ``seq - seq_start`` at ``t = index / rate_hz``,
    so a reader can recompute the truth of every frame it heard.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    n = t.shape[0]
    out = np.zeros((n, k, 6))
    out[:, :, 5] = 1.0
    if trajectory == "circle":
        assert rig.workspace is not None  # always set by Rig
        lo, hi = rig.workspace.as_array()
        for j in range(k):
            w = 2 * np.pi * t / period_s + 2 * np.pi * j / k
            out[:, j, 0] = CIRCLE_RADIUS_MM * np.cos(w)
            out[:, j, 1] = CIRCLE_RADIUS_MM * np.sin(w)
            out[:, j, 2] = CIRCLE_Z_MM if k == 1 else lo[2] + (hi[2] - lo[2]) * (j + 0.5) / k
    elif trajectory == "static":
        out[:, :, 0] = (np.arange(k) - (k - 1) / 2.0) * STATIC_SPACING_MM
        out[:, :, 2] = CIRCLE_Z_MM
    else:
        raise MagrsError(f"trajectory: {trajectory!r} is not a function of time (random-walk is stateful)")
    return out if k > 1 else out[:, 0]


def wire_bytes_per_frame(rig: Rig, protocol: str) -> int:
    """Typical bytes per frame on the wire (binary: exact; text: an estimate)."""
    n = rig.n_sensors
    if protocol == "binary":
        size = 18 + 7 * n
        return size + 1 + size // 254 + 1
    return 24 + 3 * n * 6


def run_emulator(
    emulator: Emulator,
    port: Optional[str] = None,
    *,
    baudrate: int = 921600,
    frames: Optional[int] = None,
    seconds: Optional[float] = None,
    fault_log: Optional[Union[str, Path]] = None,
    wait: bool = True,
    linger_s: float = 2.0,
    out: IO[str] = sys.stdout,
    err: IO[str] = sys.stderr,
) -> int:
    """``magrs emulate``: stream ``emulator`` into ``port`` or a new pseudo-terminal.

    Prints ``PORT <path>`` as the first line of ``out`` (flushed), streams
    until ``frames`` / ``seconds`` or SIGINT/SIGTERM, and prints a summary of
    what was sent and injected on ``err``.

    Parameters
    ----------
    emulator : Emulator
        The firmware to play (rig, trajectory, rate, protocol, faults).
    port : str, optional
        A pyserial URL or device to write to; default: a new pseudo-terminal.
    baudrate : int
        Line speed of ``port``; a warning goes to ``err`` when the rate needs more.
    frames, seconds : optional
        Stop after this many frames / this long (s); default: until a signal.
    fault_log : path, optional
        One JSON line per injected fault, then a ``{"summary": ...}`` line.
    wait : bool
        Pseudo-terminal: wait until a reader opens it before streaming.
    linger_s : float
        Pseudo-terminal: at the end, keep it open this long (s) for the reader to drain it.
    out, err : text streams

    Returns
    -------
    int
        The exit status (0).
    """
    _warn_baud(emulator, baudrate, err)
    stop = StopFlag()
    log_cm = open(fault_log, "w") if fault_log else contextlib.nullcontext(None)
    with _stop_on_signals(stop), log_cm as log, _Output(port, baudrate, stop) as dest:
        print(f"PORT {dest.name}", file=out, flush=True)
        if dest.pty is not None and wait and not dest.pty.wait_connected(stop):
            return 0
        try:
            rep = emulator.stream(
                dest.write, frames=frames, seconds=seconds, stop=stop, connected=dest.connected, fault_log=log
            )
        except OSError as e:
            raise MagrsError(f"writing to {dest.name} failed ({e})") from None
        if dest.pty is not None and not stop.is_set():
            # let the reader drain what is buffered before the pseudo-terminal goes away
            t_end = time.perf_counter() + linger_s
            while time.perf_counter() < t_end and dest.pty.connected() and not stop.is_set():
                sleep_unless_stopped(stop, 0.02)
        if log is not None:
            log.write(json.dumps({"summary": rep.as_dict()}) + "\n")
        print(
            f"magrs emulate: {rep.packets} packets ({rep.intact} intact, {rep.unheard} unheard) at "
            f"{rep.rate_hz:.2f} Hz; injected bit_flips={rep.bit_flips} drop_bytes={rep.drop_bytes} "
            f"truncated={rep.truncated} garbage={rep.garbage_bursts} seq_jumps={rep.seq_jumps}",
            file=err,
            flush=True,
        )
    return 0


def _warn_baud(emulator: Emulator, baudrate: int, err: IO[str]) -> None:
    need = wire_bytes_per_frame(emulator.rig, emulator.protocol) * 10 * emulator.rate_hz
    if need > baudrate:
        print(
            f"magrs emulate: warning: {emulator.rate_hz:g} Hz of {emulator.protocol} frames needs about "
            f"{need:.0f} baud, more than --baud {baudrate}: a real UART would fall behind",
            file=err,
        )


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Within the block SIGINT/SIGTERM set ``stop`` (main thread only); the old handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class _Output:
    """Where :func:`run_emulator` writes: a pyserial URL or device, or a new :class:`PtyPort`."""

    def __init__(self, port: Optional[str], baudrate: int, stop: Optional[threading.Event] = None) -> None:
        self.pty: Optional[PtyPort] = None
        self.port: Any = None
        self.connected: Optional[Callable[[], bool]] = None
        if port:
            import serial

            try:
                self.port = serial.serial_for_url(port, baudrate=baudrate, write_timeout=5.0)
            except (serial.SerialException, OSError, ValueError) as e:
                raise MagrsError(f"cannot open {port} ({e})") from None
            self.name: str = port
            self.write: Callable[[bytes], Any] = self.port.write
        else:
            self.pty = PtyPort(stop)
            self.name = self.pty.name
            self.write = self.pty.write
            self.connected = self.pty.connected

    def __enter__(self) -> _Output:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.port is not None:
            with contextlib.suppress(Exception):
                self.port.flush()
                self.port.close()
        if self.pty is not None:
            self.pty.close()


__all__ = [
    "TRAJECTORIES",
    "EmittedFrame",
    "Emulator",
    "EmulatorReport",
    "Faults",
    "PtyPort",
    "run_emulator",
    "trajectory_poses",
    "wire_bytes_per_frame",
]
