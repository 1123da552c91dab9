"""The figures of the seed paper's evaluation (Fig. 4-9) as PNG files.

:func:`write_figures` draws them from a :class:`FigureData` that
:func:`magrs.evaluate.table.evaluate` fills; matplotlib is imported lazily
(the ``[plot]`` extra).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..solve.result import pose_errors


@dataclass(frozen=True)
class FigureData:
    """What the figures show.

    Attributes
    ----------
    truth : ndarray, shape (T, 6)
        Reference poses of the test frames (mm, unit axis).
    baseline : ndarray, shape (T, 6)
        Poses of the dipole LM (baseline).
    lut : ndarray, shape (T, 6)
        Poses of PIRNet + LUT.
    speed : dict
        The speed experiment (:func:`magrs.evaluate.table.speed`): ``t_lm_s``,
        ``t_lm_lut_s`` (frames,) s and the means ``per_call_lm_us``, ``per_call_lm_lut_us``.
    direct : ndarray, shape (T, 6), optional
        Poses of the direct variant (drawn beside PIRNet + LUT in Fig. 7).
    dynamic : dict, optional
        The dynamic experiment (:func:`magrs.evaluate.table.dynamic_rows`):
        ``truth`` and ``lut`` poses, ``baseline_pos_err``, ``lut_pos_err`` (mm)
        and ``lut_ori_err`` (deg) per frame.
    """

    truth: np.ndarray
    baseline: np.ndarray
    lut: np.ndarray
    speed: dict[str, Any]
    direct: Optional[np.ndarray] = None
    dynamic: Optional[dict[str, Any]] = None


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> str:
    """Write a figure atomically (a temporary file beside ``path`` renamed into place)."""
    from ..io import atomic_output

    fig.tight_layout()
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=110, format=Path(path).suffix.lstrip(".") or "png")
    finally:
        _pyplot().close(fig)
    return str(path)


def scatter3d(path: Path, truth: np.ndarray, est: np.ndarray, title: str) -> str:
    """Reference and estimated positions (T, 6) in 3-D (Fig. 4 / 6); returns the file written."""
    fig = _pyplot().figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(*truth[:, :3].T, s=10, c="tab:blue", label="reference")
    ax.scatter(*est[:, :3].T, s=10, c="tab:red", marker="x", label="estimate")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title)
    ax.legend()
    return _save(fig, path)


def error_plot(
    path: Path, pe: np.ndarray, oe: np.ndarray, title: str, extra: Optional[tuple[np.ndarray, np.ndarray]] = None
) -> str:
    """Position (mm) and orientation (deg) error per test frame (Fig. 5 / 7), ``extra`` the direct variant's."""
    fig, axs = _pyplot().subplots(2, 1, figsize=(8, 5), sharex=True)
    axs[0].plot(pe, ".", ms=3, label=f"mean {np.nanmean(pe):.2f} mm")
    axs[1].plot(oe, ".", ms=3, label=f"mean {np.nanmean(oe):.2f} deg")
    if extra is not None:
        axs[0].plot(extra[0], ".", ms=3, label=f"direct, mean {np.nanmean(extra[0]):.2f} mm")
        axs[1].plot(extra[1], ".", ms=3, label=f"direct, mean {np.nanmean(extra[1]):.2f} deg")
    axs[0].set_ylabel("position error (mm)")
    axs[1].set_ylabel("orientation error (deg)")
    axs[1].set_xlabel("test frame")
    axs[0].legend()
    axs[1].legend()
    axs[0].set_title(title)
    return _save(fig, path)


def dynamic_plot(path: Path, dyn: dict[str, Any]) -> str:
    """Fig. 8: the tracked circle and the tracking error per frame."""
    fig = _pyplot().figure(figsize=(11, 4.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(*dyn["truth"][:, :3].T, c="tab:blue", label="reference")
    ax.plot(*dyn["lut"][:, :3].T, c="tab:red", lw=0.8, label="tracked (PIRNet + LUT)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend()
    ax.set_title("(a) circular track, r = 82.5 mm")
    a2 = fig.add_subplot(1, 2, 2)
    a2.plot(dyn["baseline_pos_err"], lw=0.8, label="baseline, mm")
    a2.plot(dyn["lut_pos_err"], lw=0.8, label="PIRNet + LUT, mm")
    a2.plot(dyn["lut_ori_err"], lw=0.8, label="PIRNet + LUT, deg")
    a2.set_xlabel("frame")
    a2.set_ylabel("tracking error")
    a2.set_title("(b) tracking error")
    a2.legend()
    return _save(fig, path)


def speed_plot(path: Path, speed: dict[str, Any]) -> str:
    """Fig. 9: time per live frame (one :meth:`Tracker.step` each), LM alone and LM + LUT."""
    fig, ax = _pyplot().subplots(figsize=(8, 4))
    ax.plot(1e6 * speed["t_lm_s"], lw=0.6, label=f"LM alone, mean {speed['per_call_lm_us']:.1f} us")
    ax.plot(1e6 * speed["t_lm_lut_s"], lw=0.6, label=f"LM + LUT, mean {speed['per_call_lm_lut_us']:.1f} us")
    ax.set_xlabel("frame")
    ax.set_ylabel("time per frame (us), one Python call each")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("Computation time (warm start, one thread)")
    return _save(fig, path)


def write_figures(out: Path, data: FigureData) -> list[str]:
    """Fig. 4-9 as PNG files in ``out`` (Fig. 8 only with the dynamic experiment); the files written."""
    out = Path(out)
    pe_b, oe_b = pose_errors(data.baseline, data.truth)
    pe_l, oe_l = pose_errors(data.lut, data.truth)
    direct = None if data.direct is None else pose_errors(data.direct, data.truth)
    files = [
        scatter3d(out / "fig4_positions_baseline.png", data.truth, data.baseline, "LM on the dipole model (baseline)"),
        error_plot(out / "fig5_errors_baseline.png", pe_b, oe_b, "Errors of the baseline"),
        scatter3d(out / "fig6_positions_pirnet_lut.png", data.truth, data.lut, "PIRNet + lookup table"),
        error_plot(out / "fig7_errors_pirnet_lut.png", pe_l, oe_l, "Errors after PIRNet + LUT compensation", direct),
    ]
    if data.dynamic is not None:
        files.append(dynamic_plot(out / "fig8_dynamic.png", data.dynamic))
    files.append(speed_plot(out / "fig9_speed.png", data.speed))
    return files
