"""Live tracking: frames from a port through :class:`magrs.pipeline.Tracker`
(the one pipeline), the packet-to-pose latency, the live displays and the
pose sinks behind ``magrs track``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Optional, Union

import numpy as np

from ..errors import MagrsError
from ..io import PosesWriter
from ..pipeline import Tracker
from ..rig import Rig
from .port import Frame, SerialReader
from .protocol import Counters
from .record import RunResult, _check_limits, _loop, _reader_options, _stop_on_signals, run_result


# ---------------------------------------------------------------------- track
@dataclass
class TrackedPose:
    """One live pose (what ``magrs track --json`` prints per frame).

    Attributes
    ----------
    seq : int
    t : float
        Unwrapped MCU time, s.
    pose : ndarray, shape (6,), or (K, 6) for K > 1 magnets
        x, y, z (mm) and unit north-pole axis of each magnet (identities kept
        from frame to frame); NaN when no solution.
    residual_uT : float
    converged : bool
        The solver stopped on its convergence test, nothing more (not that
        the pose explains the readings: see the residual against the noise).
    latency_us : float
        From the packet's complete arrival (delimiter read) to the pose, µs.
    fit_ok : bool
        The residual passes the chi-square test against the noise floor.
    covariance : ndarray, shape (6, 6) or (K, 6, 6), optional
        Cramér–Rao covariance of each magnet's pose.
    covariance_joint : ndarray, shape (6K, 6K), optional
        K > 1 magnets: the joint bound.
    """

    seq: int
    t: float
    pose: np.ndarray
    residual_uT: float
    converged: bool
    latency_us: float
    fit_ok: bool = False
    covariance: Optional[np.ndarray] = None
    covariance_joint: Optional[np.ndarray] = None

    def as_json(self) -> str:
        """One JSON object: seq, t, pose ([6], or [K][6] for K > 1 magnets; null where NaN), residual_uT,
        converged, latency_us."""
        p = [None if not math.isfinite(v) else round(float(v), 6) for v in self.pose.reshape(-1)]
        pose: list[Any] = p if self.pose.ndim == 1 else [p[6 * j : 6 * j + 6] for j in range(self.pose.shape[0])]
        r = None if not math.isfinite(self.residual_uT) else round(self.residual_uT, 6)
        return json.dumps(
            {
                "seq": self.seq,
                "t": round(self.t, 6),
                "pose": pose,
                "residual_uT": r,
                "converged": bool(self.converged),
                "latency_us": round(self.latency_us, 1),
            }
        )


def step_frame(tracker: Tracker, frame: Frame) -> TrackedPose:
    """Solve one :class:`Frame` with the pipeline (saturated components left
    out); the latency runs from the packet's arrival to the return."""
    b = frame.B if frame.n_saturated == 0 else np.where(frame.saturated, np.nan, frame.B)
    r = tracker.step(b, frame.t)
    lat = (time.perf_counter() - frame.t_arrival) * 1e6
    return TrackedPose(seq=frame.seq, t=frame.t, pose=r.pose, residual_uT=r.residual_uT, converged=r.converged,
                       latency_us=lat, fit_ok=r.fit_ok, covariance=r.covariance,
                       covariance_joint=r.covariance_joint)  # fmt: skip


_KEYWORDS = {"source": "model", "model": "calibrated"}  # n_magnets keeps its name
"""Pipeline keyword -> :func:`track` keyword, for its error messages."""


def live_pipeline(
    rig: Rig,
    tracker: Optional[Tracker] = None,
    *,
    model: str = "dipole",
    lut: Any = None,
    pirnet: Any = None,
    calibrated: Any = None,
    n_magnets: int = 1,
) -> Tracker:
    """The :class:`magrs.pipeline.Tracker` of :func:`track`: ``tracker`` as
    given, or one built from ``model`` (source), ``calibrated``, ``lut``, ``pirnet`` and ``n_magnets``."""
    if tracker is not None:
        given = [k for k, v in (("model", model != "dipole"), ("lut", lut is not None), ("pirnet", pirnet is not None),
                                ("calibrated", calibrated is not None), ("n_magnets", n_magnets != 1))
                 if v]  # fmt: skip
        if given:
            raise MagrsError(f"tracker: a built pipeline fixes the method; {', '.join(given)} cannot act with it")
        if tracker.rig.n_sensors != rig.n_sensors:
            raise MagrsError(f"tracker: made for {tracker.rig.n_sensors} sensors, the rig has {rig.n_sensors}")
        return tracker
    try:
        return Tracker(rig, source=model, model=calibrated, pirnet=pirnet, lut=lut, n_magnets=n_magnets)
    except MagrsError as e:
        head, sep, rest = str(e).partition(":")
        raise (MagrsError(f"{_KEYWORDS[head]}{sep}{rest}") if head in _KEYWORDS else e) from None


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
        if tp is not None and tp.pose.ndim == 2 and np.all(np.isfinite(tp.pose)):
            at = "  ".join(f"{j}: {x:6.1f} {y:6.1f} {z:6.1f}" for j, (x, y, z) in enumerate(tp.pose[:, :3]))
            pos = f"{at} mm  res {tp.residual_uT:6.3f} uT  lat {tp.latency_us:6.0f} us"
        elif tp is not None and np.all(np.isfinite(tp.pose)):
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
    """Where the poses go: ``.csv`` (one line per frame) or HDF5 (:class:`magrs.io.PosesWriter`,
    ``/estimates/pose`` (T, 6) or (T, K, 6), the covariances and fit_ok), both appended as they
    come (at least every 0.1 s) and closed valid when the loop ends, also on Ctrl-C or port loss."""

    def __init__(self, path: Optional[Union[str, Path]], label: str, n_magnets: int = 1, frame: str = "array") -> None:
        self.path = None if path is None else Path(path)
        self.k = n_magnets
        self.csv: Optional[IO[str]] = None
        self.h5: Optional[PosesWriter] = None
        self._rows: list[TrackedPose] = []
        self._last_flush = time.perf_counter()
        if self.path is not None and self.path.suffix.lower() == ".csv":
            self.csv = open(self.path, "w")
            cols = "x,y,z,mx,my,mz" if n_magnets == 1 else ",".join(
                f"{c}{j}" for j in range(n_magnets) for c in ("x", "y", "z", "mx", "my", "mz"))  # fmt: skip
            self.csv.write(f"seq,t,{cols},residual_uT,converged,latency_us\n")
        elif self.path is not None:
            suffix = "" if n_magnets == 1 else f" x{n_magnets} magnets"
            self.h5 = PosesWriter(self.path, n_magnets, model=f"{label}{suffix} (live, magrs track)", frame=frame,
                                  covariance=True, fit_ok=True)  # fmt: skip

    def add(self, tp: TrackedPose) -> None:
        if self.csv is not None:
            vals = ",".join(f"{v:.6f}" for v in tp.pose.reshape(-1))
            self.csv.write(f"{tp.seq},{tp.t:.6f},{vals},{tp.residual_uT:.6f},{int(tp.converged)},{tp.latency_us:.1f}\n")
        elif self.h5 is not None:
            self._rows.append(tp)
        now = time.perf_counter()
        if now - self._last_flush > 0.1 or len(self._rows) >= 256:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        if self.csv is not None:
            self.csv.flush()
        elif self.h5 is not None and self._rows:
            rows, self._rows = self._rows, []
            cov_shape = (6, 6) if self.k == 1 else (self.k, 6, 6)
            nan_cov = np.full(cov_shape, np.nan)
            items = {"covariance": [nan_cov if r.covariance is None else r.covariance for r in rows],
                     "fit_ok": [r.fit_ok for r in rows]}  # fmt: skip
            if self.k > 1:
                nan_j = np.full((6 * self.k, 6 * self.k), np.nan)
                items["covariance_joint"] = [nan_j if r.covariance_joint is None else r.covariance_joint for r in rows]
            self.h5.append([r.pose for r in rows], [r.residual_uT for r in rows], [r.converged for r in rows],
                           **items)  # fmt: skip
            self.h5.flush()

    def close(self) -> None:
        try:
            self.flush()
        finally:
            if self.csv is not None:
                self.csv.close()
                self.csv = None
            if self.h5 is not None:
                self.h5.close()
                self.h5 = None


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
        assert rig.workspace is not None  # always set by Rig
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
        p = tp.pose.reshape(-1, 6)  # one row per magnet
        self.pt.set_data_3d(p[:, 0], p[:, 1], p[:, 2])
        if self.quiver is not None:
            self.quiver.remove()
        self.quiver = self.ax.quiver(p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4], p[:, 5], length=20.0, color="r")
        self.plt.pause(0.001)


class _Outputs:
    """Where each live pose goes: the pose file, JSON lines, a callback, the 3D view, the status line."""

    def __init__(
        self,
        rig: Rig,
        pipe: Tracker,
        *,
        out: Optional[Union[str, Path]],
        json_out: Optional[IO[str]],
        display: Optional[IO[str]],
        view: bool,
        on_pose: Optional[Callable[[TrackedPose, Frame], None]],
    ) -> None:
        self.viewer = _View(rig) if view else None
        self.sink = _PoseSink(out, pipe.label, pipe.n_magnets, pipe.frame)
        self.json_out = json_out
        self.on_pose = on_pose
        self.display = _Display(display) if display is not None else None
        self.latency_us: list[float] = []
        self.last: Optional[TrackedPose] = None

    def emit(self, tp: TrackedPose, frame: Frame) -> None:
        self.latency_us.append(tp.latency_us)
        self.last = tp
        self.sink.add(tp)
        if self.json_out is not None:
            self.json_out.write(tp.as_json() + "\n")
            self.json_out.flush()
        if self.on_pose is not None:
            self.on_pose(tp, frame)
        if self.viewer is not None:
            self.viewer.update(tp)

    def status(self, counters: Counters, force: bool = False) -> None:
        if self.display is not None:
            self.display.update(len(self.latency_us), self.last, counters, force=force)

    def close(self, counters: Counters) -> None:
        try:
            self.sink.close()
        finally:
            if self.display is not None:
                self.status(counters, force=True)
                self.display.close()


def track(
    port: Any,
    rig: Rig,
    *,
    tracker: Optional[Tracker] = None,
    model: str = "dipole",
    lut: Any = None,
    pirnet: Any = None,
    calibrated: Any = None,
    n_magnets: int = 1,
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
    busy_poll: bool = False,
) -> RunResult:
    """Live poses from a port through the pipeline: one warm-started solve per frame.

    Parameters
    ----------
    port, rig, frames, seconds, protocol, baudrate, stall_timeout, reconnect, reconnect_timeout
        See :func:`magrs.hardware.record.record`.
    tracker : magrs.pipeline.Tracker, optional
        The pipeline to run (``magrs track`` builds it as ``magrs localize``
        does); it continues from its current track. Excludes the next four.
    model : str
        Source model (``"dipole"``, ``"octupole"``, ``"exact"``) of the pipeline built here.
    lut, pirnet : optional
        The correction (:class:`magrs.solve.lut.LookupTable` or ``.npz`` path;
        PIRNet or ``.pt`` path): the table corrects the dipole estimate (a
        PIRNet given with it is checked to match it and supplies the stored
        background); a PIRNet alone is the direct variant.
    calibrated : CalibratedModel or path, optional
        A calibrated model (``magrs diagnose``'s model.json) as base physics;
        poses then come in its reference frame.
    n_magnets : int
        K magnets at once (docs/multi.md; a source model only): each frame's
        pose is (K, 6), warm-started from the previous frame (identities kept;
        a lost magnet re-found by a multi-start of its own). The first frame
        is solved cold: identical magnets take the order of that solve.
    out : path, optional
        Poses to write: ``.csv`` or HDF5 (``docs/formats.md`` section 4:
        pose, residual_uT, converged, covariance, fit_ok; K > 1:
        covariance_joint), both appended as they come (at least every 0.1 s)
        and closed valid when the loop ends, also on Ctrl-C or port loss.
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
    pipe = live_pipeline(rig, tracker, model=model, lut=lut, pirnet=pirnet, calibrated=calibrated, n_magnets=n_magnets)
    outs = _Outputs(rig, pipe, out=out, json_out=json_out, display=display, view=view, on_pose=on_pose)
    rd = reader or SerialReader(port, **_reader_options(protocol, baudrate, rig, stall_timeout, reconnect,
                                                        reconnect_timeout), busy_poll=busy_poll)  # fmt: skip

    def on_frames(fr: list[Frame]) -> None:
        for f in fr:
            outs.emit(step_frame(pipe, f), f)
        outs.status(rd.counters)

    state: dict[str, Any] = {}
    with _stop_on_signals(rd, state):
        try:
            n, reason, error = _loop(rd, rig, on_frames, frames=frames, seconds=seconds, state=state)
        finally:
            try:
                outs.close(rd.counters)
            finally:
                if reader is None:
                    rd.close()
    return run_result(rd, n, reason, error, np.array(outs.latency_us))


__all__ = ["TrackedPose", "live_pipeline", "step_frame", "track"]
