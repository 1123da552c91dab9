"""The localisation pipeline: base physics + an optional correction.

This module is the one place where magrs decides which localiser runs.
``magrs localize``, ``magrs track``, ``magrs evaluate``, ``magrs demo`` and
the serial tracker only build a :class:`Tracker` and call it.

* **base physics**: a nominal source model (``source="dipole"``,
  ``"octupole"``, ``"exact"``) or a calibrated model (``model=``: a
  :class:`~magrs.physics.model.CalibratedModel` or a model.json path); a
  PIRNet or table trained on a calibrated base brings that model along.
* **correction**: none, the lookup table (``lut=``: the paper's method,
  eq. 12-13), or LM on the PIRNet-corrected model (``pirnet=`` alone: the
  direct variant).

Combinations (docs/pipeline.md has the same table; a combination not listed
is refused with a :class:`MagrsError` naming the option):

=================  ==============  ====================  ====================================
base               correction      fit_background /      readings
                                   fit_strength
=================  ==============  ====================  ====================================
source             none            per frame             as given
dipole             lut             per frame, then table minus the background block (1)
dipole             pirnet          refused               minus the background block (1)
calibrated         none            once per batch (2)    raw (the model holds the background)
calibrated         lut / pirnet    refused (3)           raw
=================  ==============  ====================  ====================================

(1) the recording's magnet-removed mean (``background_uT=`` of
:meth:`Tracker.localize`), else the one stored with the table, else the
PIRNet's. With both ``pirnet`` and ``lut`` the table corrects (the paper's
method: it is built from that PIRNet; both must have the same base) and the
PIRNet's stored background is the last fallback. (2) the ambient field / magnet strength
of the calibrated model re-fitted jointly with every pose
(:func:`magrs.solve.calibrated.refit_calibrated`); per-frame ``step``
refuses it (fit on a batch first: :meth:`Tracker.refit`). (3) the network
learnt the residual of exactly that model.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Callable, Optional, Union

import numpy as np

from . import _core
from ._validate import MAX_THREADS, int_option, poses_array, readings_array, times_array
from .errors import MagrsError
from .physics.model import CalibratedModel, as_calibrated
from .physics.simulation import multi_poses_array
from .physics.sources import MODELS, source_kwargs
from .rig import Rig
from .solve.calibrated import localize_calibrated, refit_calibrated
from .solve.detect import FrameTests, angles_axis, axis_angles, bounded_solve
from .solve.frame import Answer, CalibratedStep, SourceStep, frame_array
from .solve.lut import LookupTable
from .solve.result import TERMINATIONS, Localization
from .solve.source import localize_source

PathLike = Union[str, "os.PathLike[str]"]


StepResult = _core.StepResult
"""One frame of :meth:`Tracker.step` (``pose``, ``residual_uT``, ``covariance``, ``converged``,
``fit_ok``, ``present``, ``outside``, ``covariance_joint``; immutable): built in the core, so that
the lean per-frame paths return it from one core call (its docstring has the fields)."""


def _no_step() -> StepResult:
    return StepResult(np.full(6, np.nan), math.nan, np.full((6, 6), np.nan), False)


MULTI_LOST_FRAMES = 10
"""K > 1 magnets, :meth:`Tracker.step`: frames in a row still lost after the fallbacks before the
track takes the new solution (until then it stays on the last frame explained)."""

_FAR_POSE = np.array([[0.0, 0.0, 1e7, 0.0, 0.0, 1.0]])
"""A magnet 10 km away: a calibrated model's prediction there is its background alone."""


def _step_time(t_s: Any) -> np.ndarray:
    """A live frame's time (1,) s, else a MagrsError."""
    return np.array([_check_time(t_s)])


def _check_time(t_s: Any) -> float:
    """A live frame's time in s (finite), else a MagrsError."""
    try:
        t = float(t_s)
    except (TypeError, ValueError):
        raise MagrsError("frame_uT, t_s: expected an (N, 3) array of uT and a time in s") from None
    if not math.isfinite(t):
        raise MagrsError(f"t_s: expected a finite frame time in s, got {t_s!r}")
    return t


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise MagrsError(f"{name}: expected True or False, got {value!r}")
    return bool(value)


class Tracker:
    """Base physics + optional correction, for batches and live frames.

    Parameters
    ----------
    rig : Rig
    source : str
        Nominal source model (``"dipole"``, ``"octupole"``, ``"exact"``).
    model : CalibratedModel or path, optional
        A calibrated model (model.json of ``magrs diagnose``) as base physics.
    pirnet : PIRNet or path, optional
        A PIRNet (``.pt``): the direct variant alone, or the model the table was built from.
    lut : LookupTable or path, optional
        A lookup table (``.npz``) correcting the base estimates.
    init : array_like, shape (6,), optional
        First pose of a track (else the first frame is solved cold).
    fit_background, fit_strength : bool
        Estimate the ambient field / the magnet strength (see the module's table).
    threads : int, optional
        Worker threads of batch calls (``step`` uses one).
    min_components : int
        A frame with fewer usable reading components gets no solution (NaN).
    bounded : bool
        Keep every pose's centre inside the rig's workspace box (a frame whose
        solution leaves it is re-solved with the centre bounded; flagged
        ``outside`` either way).
    n_magnets : int
        K magnets at once (docs/multi.md): a source model only; ``init`` is
        then (K, 6), :meth:`localize` returns a
        :class:`~magrs.solve.multi.MultiLocalization` and :meth:`step` a
        :class:`StepResult` with pose (K, 6) and covariance (K, 6, 6).

    Every frame is tested (:mod:`magrs.solve.detect`): ``fit_ok`` (chi-square of
    the residual against the noise floor), ``present`` (a magnet is detected;
    the pose is NaN where not) and ``outside`` (the workspace box).
    """

    def __init__(
        self,
        rig: Rig,
        *,
        source: str = "dipole",
        model: Any = None,
        pirnet: Any = None,
        lut: Any = None,
        init: Optional[Any] = None,
        fit_background: bool = False,
        fit_strength: bool = False,
        threads: Optional[int] = None,
        min_components: int = 5,
        bounded: bool = False,
        n_magnets: int = 1,
    ) -> None:
        self.n_magnets = int_option("n_magnets", n_magnets, lo=1, hi=8)
        if self.n_magnets > 1:
            self._multi_init(model, pirnet, lut, bounded)
        if not isinstance(rig, Rig):
            raise MagrsError(f"rig: expected a magrs.Rig, got {type(rig).__name__}")
        if source not in MODELS:
            raise MagrsError(f"source: unknown source model {source!r} (available: {', '.join(MODELS)})")
        self.rig = rig
        self._n_sensors = rig.n_sensors
        self.source = source
        self.fit_background = _flag("fit_background", fit_background)
        self.fit_strength = _flag("fit_strength", fit_strength)
        self.threads = int_option("threads", threads, lo=1, hi=MAX_THREADS, optional=True)
        self.min_components = int_option("min_components", min_components, lo=0, hi=3 * rig.n_sensors)
        self.min_components += 3 * self.fit_background + self.fit_strength
        self.lut: Optional[LookupTable] = _load_lut(lut)
        self.pirnet = _load_pirnet(pirnet)
        self.model: Optional[CalibratedModel] = None if model is None else as_calibrated(model)
        self._plan()
        self.bounded = _flag("bounded", bounded)
        self._tests_setup()
        self._lean: Optional[SourceStep] = None  # the lean per-frame path (source model, no correction)
        if self.model is None and self.correction == "none":
            self._lean = SourceStep(
                rig,
                source,
                fit_strength=self.fit_strength,
                fit_background=self.fit_background,
                min_components=self.min_components,
                tests=self._tests,
            )
        self._cal: Optional[CalibratedStep] = None
        self._given_model = self.model  # what batch re-fits start from
        self._refitted = False
        if self.n_magnets > 1:
            from .solve.multi import MultiStep

            self._lean = None
            self._multi = MultiStep(rig, self.n_magnets, source, fit_strength=self.fit_strength,
                                    fit_background=self.fit_background)  # fmt: skip
            self._box_lists = rig.workspace.as_array().tolist()
            self._init = None if init is None else multi_poses_array("init", init, self.n_magnets)[0]
            self.reset()
            return
        first = None if init is None else poses_array("init", init)
        if first is not None and first.shape[0] != 1:
            raise MagrsError(f"init: expected one pose (6,), got shape {first.shape}")
        self._init = None if first is None else first[0]
        self.reset()

    # ------------------------------------------------------------ the choice
    def _plan(self) -> None:
        """Check that the pieces fit the rig and each other; fix base and correction."""
        n = self.rig.n_sensors
        for piece, name in ((self.model, "model"), (self.pirnet, "pirnet"), (self.lut, "lut")):
            if piece is not None and piece.rig.n_sensors != n:
                raise MagrsError(f"{name}: made for {piece.rig.n_sensors} sensors, the rig has {n}")
            if piece is not None and not np.allclose(piece.rig.sensor_positions, self.rig.sensor_positions, atol=1e-6):
                raise MagrsError(f"{name}: made for other sensor positions than the rig's (another rig?)")
        phys_pirnet = self.pirnet is not None and self.pirnet.base is not None
        phys_lut = self.lut is not None and self.lut.base_model is not None
        if self.pirnet is not None and self.lut is not None and phys_pirnet != phys_lut:
            raise MagrsError(
                "pirnet: the PIRNet and the lookup table do not pair: one is for physics + PIRNet "
                "(calibrated base), the other for the dipole"
            )
        if self.model is not None and (
            (self.lut is not None and not phys_lut) or (self.pirnet is not None and not phys_pirnet)
        ):
            name = "lut" if self.lut is not None and not phys_lut else "pirnet"
            raise MagrsError(
                f"{name}: made for the dipole LM; with a calibrated model use one trained on it "
                "(magrs train --model DIR/model.json, then magrs build-lut)"
            )
        self.model = self._calibrated_base(phys_pirnet, phys_lut)
        self.correction = "lut" if self.lut is not None else "pirnet" if self.pirnet is not None else "none"
        corrected = self.correction != "none"
        if self.model is not None and self.source != "dipole":
            raise MagrsError(f"source: {self.source!r} does not act with a calibrated model (it fixes its own source)")
        if corrected and self.model is None and self.source != "dipole":
            raise MagrsError(
                f"source: the {self.correction} corrects the dipole LM; {self.source!r} is refused with it"
            )
        fit = "fit_background" if self.fit_background else "fit_strength" if self.fit_strength else None
        if fit and corrected and (self.model is not None or self.correction == "pirnet"):
            what = "physics + PIRNet" if self.model is not None else "the PIRNet direct variant"
            raise MagrsError(f"{fit}: {what} is trained on a fixed base and does not re-fit it")

    def _calibrated_base(self, phys_pirnet: bool, phys_lut: bool) -> Optional[CalibratedModel]:
        """The calibrated model shared by ``model``, a calibrated-base PIRNet and a physics table."""
        found: list[tuple[str, CalibratedModel]] = []
        if self.model is not None:
            found.append(("model", self.model))
        if phys_pirnet:
            found.append(("pirnet", self.pirnet.base.model))
        if phys_lut:
            assert self.lut is not None and self.lut.base_model is not None
            found.append(("lut", as_calibrated(json.loads(self.lut.base_model), where="lut")))
        if not found:
            return None
        for name, m in found:
            if not np.allclose(m.rig.sensor_positions, self.rig.sensor_positions, atol=1e-6):
                raise MagrsError(f"{name}: its calibrated model was made for other sensor positions (another rig?)")
        ref_name, ref = found[0]
        for name, m in found[1:]:
            if json.dumps(m.spec, sort_keys=True) != json.dumps(ref.spec, sort_keys=True):
                raise MagrsError(
                    f"{name}: its calibrated model differs from the one of {ref_name} (made from different model.json)"
                )
        return ref

    # ------------------------------------------------------------ descriptions
    @property
    def base(self) -> str:
        """``"calibrated"`` or the source model's name."""
        return "calibrated" if self.model is not None else self.source

    @property
    def frame(self) -> str:
        """``"reference"`` when the poses are in the recording's reference frame, else ``"array"``."""
        return "reference" if self.model is not None and self.model.reference_frame else "array"

    @property
    def raw_readings(self) -> bool:
        """The readings are used raw (True) or minus a magnet-removed background (False)."""
        return self.model is not None or self.correction == "none"

    @property
    def label(self) -> str:
        """What produced the poses (the poses file's ``model`` attribute)."""
        base = f"calibrated ({self.model.describe()})" if self.model is not None else self.source
        fits = (" +background" if self.fit_background else "") + (" +strength" if self.fit_strength else "")
        corr = {"none": "", "lut": " + PIRNet lookup table", "pirnet": " + PIRNet (direct LM)"}[self.correction]
        return base + fits + corr

    def stored_background(self) -> Optional[np.ndarray]:
        """The magnet-removed background stored with the table or the PIRNet (dipole base only)."""
        for piece in (self.lut, self.pirnet):
            bg = getattr(piece, "background_uT", None)
            if bg is not None:
                return np.asarray(bg, dtype=np.float64)
        return None

    # ------------------------------------------------------------ batch
    def refit(self, readings: Any, t: Optional[Any] = None) -> None:
        """Re-fit the calibrated model's ambient field / strength (as chosen) on a batch."""
        if self.model is None:
            raise MagrsError("refit: only a calibrated model is re-fitted (a source model fits per frame)")
        if not (self.fit_background or self.fit_strength):
            raise MagrsError("refit: nothing to re-fit (build the Tracker with fit_background and/or fit_strength)")
        self.model = refit_calibrated(
            self.model, readings, t, background=self.fit_background, strength=self.fit_strength
        )
        self._refitted = True

    def localize(
        self,
        readings: Any,
        t: Optional[Any] = None,
        track: bool = False,
        *,
        background_uT: Optional[Any] = None,
        chunk: Optional[int] = None,
        progress: Optional[Callable[[int], None]] = None,
        null_background_uT: Optional[Any] = None,
    ) -> Localization:
        """Localise a batch (T, N, 3) uT; frames with too few usable readings get NaN rows.

        ``t`` (T,) s: frame times, used by a calibrated model's time-dependent terms
        (lag, drift); a source model has none (the times are checked, then unused).
        ``background_uT`` (N, 3): the magnet-removed mean of the recording, subtracted
        for the dipole-base corrections (see the module's table). ``chunk`` frames
        are solved per call (tracking carries over), ``progress(n)`` after each.
        With ``fit_background``/``fit_strength`` a calibrated model is re-fitted on
        every batch (from the model as given). ``null_background_uT`` (N, 3): the
        magnet-removed mean of raw readings of a source model, the known part of
        the detection test's background-only hypothesis (:mod:`magrs.solve.detect`;
        not subtracted). Every frame gets ``fit_ok``, ``present`` and ``outside``.
        """
        track = _flag("track", track)
        if self.n_magnets > 1:
            return self._multi_localize(readings, track, background_uT, null_background_uT)  # type: ignore[no-any-return]
        b = self._prepare(readings, background_uT)
        tt = None if t is None else times_array("t", t, b.shape[0])
        step = b.shape[0] if chunk is None else int_option("chunk", chunk, lo=1, hi=None)
        if progress is not None and not callable(progress):
            raise MagrsError(f"progress: expected a callable, got {type(progress).__name__}")
        if self._init is not None and self.model is not None and track:
            raise MagrsError(
                "init: a calibrated batch track starts from the nominal localiser; init starts step() tracks"
            )
        enough = self._enough(b)
        if self._given_model is not None and (self.fit_background or self.fit_strength):
            self.model = self._given_model
            self.refit(b[enough], None if tt is None else tt[enough])
        out = _empty(b.shape[0])
        self.outside_table = 0
        prev = None if self._init is None else self._init[None]
        for s in range(0, b.shape[0], step):
            e = min(b.shape[0], s + step)
            idx = s + np.flatnonzero(enough[s:e])
            if idx.size:
                start = prev if self.model is None or not track else None  # a calibrated track follows the nominal one
                res = self._solve(b[idx], None if tt is None else tt[idx], start, track)
                _put(out, idx, res)
                if track:
                    last = res.pose[-1]
                    prev = last[None] if np.all(np.isfinite(last)) else None
            if progress is not None:
                progress(e - s)
        self._attach(out, b, tt, null_background_uT)
        return out

    def _prepare(self, readings: Any, background_uT: Optional[Any]) -> np.ndarray:
        """Validated readings (T, N, 3); for the dipole-base corrections saturated
        components are left out (NaN) before the background is subtracted."""
        b, _ = readings_array("readings", readings, self.rig.n_sensors)
        if self.raw_readings:
            if background_uT is not None:
                raise MagrsError("background_uT: only the dipole-base corrections subtract a background")
            return b
        clipped = ~(np.abs(b) < self.rig.sensor.range_uT)  # NaN compares False: no warning
        return np.where(clipped, np.nan, b) - self._background(background_uT)

    def _background(self, given: Optional[Any]) -> np.ndarray:
        n = self.rig.n_sensors
        bg = given if given is not None else self.stored_background()
        if bg is None:
            return np.zeros((n, 3))
        arr = np.asarray(bg, dtype=np.float64)
        if arr.shape != (n, 3) or not np.all(np.isfinite(arr)):
            raise MagrsError(f"background_uT: expected finite values of shape ({n}, 3), got {arr.shape}")
        return arr

    def _enough(self, b: np.ndarray) -> np.ndarray:
        if self.model is not None:  # its masked axes and clipping decide
            return np.count_nonzero(self.model.weights(b), axis=(1, 2)) >= self.min_components
        usable = np.abs(b) < self.rig.sensor.range_uT  # False for NaN and inf (no warning)
        return np.count_nonzero(usable, axis=(1, 2)) >= self.min_components

    def _solve(self, b: np.ndarray, t: Optional[np.ndarray], init: Optional[np.ndarray], track: bool) -> Localization:
        """Base physics, then the correction: the only place the method is chosen."""
        return self._correct(b, t, self._base_solve(b, t, init, track))

    def _base_solve(
        self,
        b: np.ndarray,
        t: Optional[np.ndarray],
        init: Optional[np.ndarray],
        track: bool,
        restart_rms_uT: Optional[float] = None,
    ) -> Localization:
        if self.model is not None:
            return localize_calibrated(
                self.model, b, t, init=init, init_in_array_frame=init is None, track=track, threads=self.threads
            )
        return localize_source(
            b,
            self.rig,
            init=init,
            track=track,
            model=self.source,
            fit_background=self.fit_background,
            fit_strength=self.fit_strength,
            restart_rms_uT=restart_rms_uT,
            threads=self.threads,
        )

    def _correct(self, b: np.ndarray, t: Optional[np.ndarray], res: Localization) -> Localization:
        """The correction on top of the base estimates (in place)."""
        if self.correction == "lut":
            assert self.lut is not None
            res.pose, outside = self.lut.apply(res.pose, threads=self.threads)
            self.outside_table += int(outside.sum())
        elif self.correction == "pirnet":
            from .learn.pirnet import localize_direct

            d = localize_direct(self.pirnet, b, res.pose, t=t if self.model is not None else None)
            res.pose, res.residual_uT = d["pose"], d["residual_uT"]
        return res

    # ------------------------------------------------------------ per-frame answers
    def _tests_setup(self) -> None:
        """The per-frame tests of this pipeline (fit_ok, present, outside: :mod:`magrs.solve.detect`)."""
        n = self.rig.n_sensors
        if self.model is not None:  # its own noise floor; re-fitted terms are not per-frame unknowns
            self._sigma = np.asarray(self.model.noise_uT, dtype=np.float64)
            unknowns = 5
        else:
            self._sigma = self.rig.noise_uT_axes
            unknowns = 5 + self.fit_strength + 3 * self.fit_background
        self._tests = FrameTests(self.rig, self._sigma, unknowns, weighted_cost=self.model is not None)
        self._range_uT = self.rig.range_uT_axes
        self._model_bg: tuple[Optional[CalibratedModel], bool, np.ndarray] = (None, False, np.zeros((n, 3)))

    def _used(self, b: np.ndarray) -> np.ndarray:
        """(T, N, 3) bool: the reading components the base physics uses."""
        if self.model is not None:
            return self.model.weights(b) > 0
        return np.abs(b) < self._range_uT  # False for NaN (no warning)

    def _known_background(self, t: Optional[np.ndarray], n_frames: int, given: Optional[Any]) -> np.ndarray:
        """What the background-only hypothesis knows before its fitted uniform + gradient part:
        a calibrated model's readings without the magnet, the given magnet-removed mean
        (raw readings of a source model), else zero (nothing, or already subtracted)."""
        n = self.rig.n_sensors
        if self.model is None:
            if given is None:
                return np.zeros((n, 3))
            if not self.raw_readings:
                raise MagrsError("null_background_uT: the background is already subtracted (give it as background_uT)")
            arr = np.asarray(given, dtype=np.float64)
            if arr.shape != (n, 3) or not np.all(np.isfinite(arr)):
                raise MagrsError(f"null_background_uT: expected finite values of shape ({n}, 3), got {arr.shape}")
            return arr
        if given is not None:
            raise MagrsError("null_background_uT: a calibrated model predicts its own background")
        if self._model_bg[0] is not self.model:  # cached per model (a re-fit makes a new one)
            timed = any(e in ("offset_drift", "time_lag") for e in self.model.effect_names)
            bg = _core.simulate_model(self.model.spec_json, _FAR_POSE, np.zeros(1))[0]
            self._model_bg = (self.model, timed, bg)
        if t is not None and self._model_bg[1]:  # the background changes with time
            far = np.repeat(_FAR_POSE, n_frames, axis=0)
            return _core.simulate_model(self.model.spec_json, far, np.ascontiguousarray(t, dtype=np.float64))
        return self._model_bg[2]

    def _attach(self, out: Localization, b: np.ndarray, t: Optional[np.ndarray], null_bg: Optional[Any]) -> None:
        """fit_ok, present, outside of a batch (in place); absent frames' poses NaN; bounded re-solves."""
        used = self._used(b)
        solved = np.all(np.isfinite(out.pose), axis=1)
        r0 = b - self._known_background(t, b.shape[0], null_bg)
        unknown_to_model = b if self.model is None and null_bg is not None else None  # the LM saw b as given
        fit_ok, present, outside = self._tests.assess(out, r0, used, solved, unknown_to_model)
        if self.bounded:
            for i in np.flatnonzero(outside):
                fit_ok[i] = self._bound(out, int(i), b[i], used[i], None if t is None else t[i : i + 1])
        out.pose[~present] = np.nan
        out.covariance[~present] = np.nan
        out.fit_ok, out.present, out.outside = fit_ok, present, outside

    def _bound(self, res: Localization, i: int, b: np.ndarray, used: np.ndarray, t: Optional[np.ndarray]) -> bool:
        """Keep frame ``i``'s centre in the workspace box (in place); returns its fit_ok.

        Without a correction the base physics is re-solved with the centre
        bounded (projected LM from the clamped solution); with a correction
        (table, PIRNet: shifts of a few mm) the corrected centre is clamped."""
        box = self.rig.workspace.as_array()
        if self.correction != "none":
            res.pose[i, :3] = np.clip(res.pose[i, :3], box[0], box[1])
            return bool(res.fit_ok[i]) if res.fit_ok is not None else False
        k0 = self.rig.magnet.strength_uT_mm3
        pol, az = axis_angles(res.pose[i, 3:])
        start = [*res.pose[i, :3], pol, az]
        fs, fb = self.model is None and self.fit_strength, self.model is None and self.fit_background
        start += [res.strength[i] / k0] if fs else []
        start += list(res.background_uT[i]) if fb else []
        kw = source_kwargs(self.rig, self.source) if self.model is None else {}
        kw.pop("strength", None)
        to_sensor = self.rig.to_sensor_axes
        tt = np.zeros(1) if t is None else np.ascontiguousarray(t, dtype=np.float64)

        def predict(th: np.ndarray) -> np.ndarray:
            p = np.concatenate([th[:3], angles_axis(th[3], th[4])])[None]
            if self.model is not None:
                return _core.simulate_model(self.model.spec_json, p, tt)[0]
            f = _core.field_batch(self.rig.sensor_positions, p, strength=k0 * (th[5] if fs else 1.0), **kw)[0]
            return to_sensor(f + th[-3:] if fb else f)

        w = np.where(used, 1.0 / self._sigma, 0.0)
        th, chi2, conv = bounded_solve(predict, b, w, np.array(start, dtype=np.float64), box)
        pred = predict(th)
        res.pose[i] = np.concatenate([th[:3], angles_axis(th[3], th[4])])
        res.residual_uT[i] = math.sqrt(float(np.mean((pred[used] - b[used]) ** 2))) if used.any() else math.nan
        res.converged[i], res.covariance[i] = conv, np.nan  # no Cramér–Rao covariance on a bound
        if fs:
            res.strength[i] = k0 * th[5]
        if fb:
            res.background_uT[i] = th[-3:]
        if res.chi2 is not None:
            res.chi2[i] = chi2
        dof = int(res.n_used[i]) - self._tests.n_unknowns
        return dof <= 0 or chi2 <= self._tests.fit_threshold.one(dof)

    # ------------------------------------------------------------ live
    def reset(self) -> None:
        """Forget the track: the next :meth:`step` starts from ``init`` (or cold)."""
        self._prev: Optional[np.ndarray] = self._init  # the base physics' last estimate
        self._prev_rms = math.nan
        self._lost_frames = 0  # K > 1 magnets: frames in a row still lost after the fallbacks
        self.outside_table = 0  # queries clamped onto the table's grid in the last batch

    def step(self, frame_uT: Any, t_s: Optional[float] = None) -> StepResult:
        """Solve one live frame (N, 3) uT, warm-started from the previous one.

        The track follows the base physics' estimate (the correction is applied
        on top); as in ``localize(track=True)``, a frame whose residual exceeds
        ``max(10 sigma, 3 x the previous frame's)`` is retried by multi-start.
        A frame with too few usable components gives a NaN pose and restarts
        the track; so does one without a solution.

        The per-rig work (core options, rotations, sigmas, ranges, test
        thresholds) is done once when the Tracker is built
        (:mod:`magrs.solve.frame`); a rig changed afterwards is not seen.
        """
        lean = self._lean  # one magnet, a source model, no correction: no model, no time terms
        if lean is not None:
            if t_s is not None:
                _check_time(t_s)  # checked, not used
            try:  # a float64 (N, 3) array goes to the core as it is
                return self._step_source(lean, frame_uT)
            except TypeError:  # anything else is converted (or refused by name) here
                return self._step_source(lean, frame_array(frame_uT, self._n_sensors))
        if self.model is not None and (self.fit_background or self.fit_strength) and not self._refitted:
            name = "fit_background" if self.fit_background else "fit_strength"
            raise MagrsError(f"{name}: with a calibrated model it is fitted on a batch; call Tracker.refit(B) first")
        b = frame_array(frame_uT, self._n_sensors)
        t = None if t_s is None else _step_time(t_s)
        if self.n_magnets > 1:
            return self._multi_step(b)
        cal = self._calibrated_step()
        if cal is not None and self._prev is not None:
            out = cal.solver.step(b, self._prev, 0.0 if t is None else float(t[0]), self.bounded) if cal.fast else None
            if out is not None:  # a complete warm frame, solved, tested and booked in one core call
                done, self._prev, self._prev_rms = out
                return done
            return self._step_calibrated(cal, b, t)
        if not self.raw_readings:
            b = np.where(np.abs(b) < self.rig.sensor.range_uT, b, np.nan) - self._background(None)
        if not self._enough(b[None])[0]:
            self._prev = None
            return _no_step()
        floor = 10.0 * self.rig.sensor.noise_uT
        restart = max(floor, 3.0 * self._prev_rms) if math.isfinite(self._prev_rms) else None
        res = self._base_solve(b[None], t, None if self._prev is None else self._prev[None], False, restart)
        base = res.pose[0]
        ok = bool(np.all(np.isfinite(base)))
        self._prev = base.copy() if ok else None
        self._prev_rms = float(res.residual_uT[0]) if ok else math.nan
        done = self._step_result(self._correct(b[None], t, res), b, t)
        if not done.present and self.model is not None:  # as in _lean_result: the next frame is solved cold
            self._prev, self._prev_rms = None, math.nan
        return done

    def _calibrated_step(self) -> Optional[CalibratedStep]:
        """The lean per-frame path of a calibrated model without a correction (rebuilt after a re-fit)."""
        if self.model is None or self.correction != "none":
            return None
        if self._cal is None or self._cal.model is not self.model:
            bg = self._known_background(None, 1, None)
            self._cal = CalibratedStep(self.model, self.min_components, self._tests, bg)
        return self._cal

    def _step_source(self, lean: SourceStep, b: np.ndarray) -> StepResult:
        """:meth:`step` of a source model without a correction (``_core.FrameSolver``): a
        complete frame solved, tested and booked in one core call (``track``), a frame with
        unused components solved there and tested here, any other by the general path."""
        out = lean.solver.track(b, self._prev, self._prev_rms, self.bounded)
        if out is not None and len(out) == 3:
            res, self._prev, self._prev_rms = out
            return res
        if out is not None and len(out) == 8:  # unused components: the tests here, at its degrees of freedom
            pose, rms, cov, converged, chi2, n_used, chi2_null, k0 = out
            if pose[0] != pose[0]:  # NaN: no solution
                self._prev, self._prev_rms = None, math.nan
                return StepResult(pose, rms, cov, converged)
            fit_ok, present, outside = self._tests.assess_partial(chi2, n_used, chi2_null, k0, pose)
            if present and not (outside and self.bounded):
                self._prev, self._prev_rms = pose.copy(), rms
                return StepResult(pose, rms, cov, converged, fit_ok, True, outside)
            if not present:
                self._prev, self._prev_rms = pose, rms
                return StepResult(np.full(6, np.nan), rms, np.full((6, 6), np.nan), converged, fit_ok, False, False)
        elif out is not None:  # (): too few usable components
            self._prev = None
            return _no_step()
        rms0 = self._prev_rms
        prev = None if self._prev is None else self._prev[None]
        ans, used = lean.solve_checked(b, prev, rms0)
        if ans is None:  # too few usable components
            self._prev = None
            return _no_step()
        return self._lean_result(ans, b, used, None, lambda: lean.localization(b, prev, rms0))

    def _step_calibrated(self, cal: CalibratedStep, b: np.ndarray, t: Optional[np.ndarray]) -> StepResult:
        """:meth:`step` of a calibrated model on a warm frame (a cold one takes the general path)."""
        w = cal.weights(b)
        full = w is cal.weights_full
        if (cal.n_full if full else int(np.count_nonzero(w))) < self.min_components:
            self._prev = None
            return _no_step()
        prev = self._prev
        assert prev is not None
        ans = cal.answer(b, w, prev, t)
        r0 = (b - self._known_background(t, 1, None)).reshape(b.shape)
        return self._lean_result(ans, r0, None if full else w > 0, t, lambda: cal.solve(b, w, prev[None], t), b)

    def _lean_result(
        self,
        ans: Answer,
        r0: np.ndarray,
        used: Optional[np.ndarray],
        t: Optional[np.ndarray],
        full: Callable[[], Localization],
        b: Optional[np.ndarray] = None,
    ) -> StepResult:
        """Track update and per-frame answers of one solved frame ``ans``; ``r0`` the readings
        minus the known background, ``b`` the readings (default ``r0``), ``used`` (N, 3) the
        components used (None: all); ``full()`` the same solve as a Localization (bounded re-solve)."""
        b = r0 if b is None else b
        pose, rms, cov, converged, chi2, n_used, chi2_null = ans
        if not math.isfinite(sum(pose.tolist())):  # no solution
            self._prev, self._prev_rms = None, math.nan
            return StepResult(pose, rms, cov, converged)
        self._prev, self._prev_rms = pose.copy(), rms
        if n_used == b.size:
            used = None
        elif used is None:
            used = self._used(b[None])[0]
        null = chi2_null if chi2_null == chi2_null else None  # the core's, else computed here
        fit_ok, present, outside = self._tests.assess_one(chi2, n_used, r0, used, pose, null)
        if outside and self.bounded:
            return self._step_result(full(), b, t)
        if not present:
            if self.model is not None:  # no multi-start on a calibrated warm frame: the next one is solved cold
                self._prev, self._prev_rms = None, math.nan
            return StepResult(np.full(6, np.nan), rms, np.full((6, 6), np.nan), converged, fit_ok, False, outside)
        return StepResult(pose, rms, cov, converged, fit_ok, True, outside)

    def _step_result(self, res: Localization, b: np.ndarray, t: Optional[np.ndarray]) -> StepResult:
        """The StepResult of one solved frame, with its per-frame answers (the lean path of :meth:`_attach`)."""
        pose, cov = res.pose[0], res.covariance[0]
        if pose[0] != pose[0]:  # NaN: no solution
            return StepResult(pose, float(res.residual_uT[0]), cov, bool(res.converged[0]))
        n_used = int(res.n_used[0])
        used = None if n_used == b.size else self._used(b[None])[0]  # None: all used
        r0 = b if self.model is None else (b - self._known_background(t, 1, None)).reshape(b.shape)
        tests = self._tests
        fit_ok, present, outside = tests.assess_one(tests.chi2_first(res, used), n_used, r0, used, pose)
        if outside and self.bounded:
            res.fit_ok = np.array([fit_ok])
            fit_ok = self._bound(res, 0, b, np.ones(b.shape, dtype=bool) if used is None else used, t)
            pose, cov = res.pose[0], res.covariance[0]
        if not present:
            pose, cov = np.full(6, np.nan), np.full((6, 6), np.nan)
        return StepResult(pose, float(res.residual_uT[0]), cov, bool(res.converged[0]), fit_ok, present, outside)

    # ------------------------------------------------------------ K magnets
    def _multi_init(self, model: Any, pirnet: Any, lut: Any, bounded: bool) -> None:
        """Refuse what K > 1 magnets do not support (a calibrated model, PIRNet, a table, bounded solves)."""
        for name, value in (("model", model), ("pirnet", pirnet), ("lut", lut)):
            if value is not None:
                raise MagrsError(f"{name}: K > 1 magnets (n_magnets={self.n_magnets}) take a source model only")
        if bounded:
            raise MagrsError(f"bounded: not supported with K > 1 magnets (n_magnets={self.n_magnets})")

    def _multi_localize(self, readings: Any, track: bool, background_uT: Any, null_background_uT: Any) -> Any:
        """:meth:`localize` of K magnets (the identities of a track from ``init``)."""
        from .solve.multi import localize_multi

        if background_uT is not None:
            raise MagrsError("background_uT: K > 1 magnets solve raw readings (use fit_background)")
        return localize_multi(
            readings, self.rig, self.n_magnets, init=self._init, track=track, model=self.source,
            fit_strength=self.fit_strength, fit_background=self.fit_background, threads=self.threads,
        )  # fmt: skip

    def _multi_step(self, b: np.ndarray) -> StepResult:
        """:meth:`step` of K magnets: warm-started from the previous frame (identities kept;
        a lost magnet re-placed by a multi-start of its own, else a cold solve matched to the
        previous frame), through the lean :class:`~magrs.solve.multi.MultiStep`.

        A frame still lost after the fallbacks (no solution, or a residual above the restart
        threshold ``max(10 sigma, 3 x the track's RMS)``: a glitch, a burst of noise) does not
        move the track: the next frame starts from, and is matched to, the last frame explained,
        so a glitch cannot swap the identities; a frame after a lost one that the warm start
        does not explain (not ``fit_ok``) is also solved cold (matched to that last frame) and
        the better of the two kept. After ``MULTI_LOST_FRAMES`` lost frames in a row the track
        takes the new solution (the scene changed)."""
        k = self.n_magnets
        if np.count_nonzero(np.abs(b) < self._range_uT) < 5 * k + self.min_components - 5:
            if self._prev is not None and self._lost_frames < MULTI_LOST_FRAMES:
                self._lost_frames += 1  # a dropout is a glitch too: the track stays on the last frame explained
            else:
                self._prev, self._lost_frames = None, 0
            return StepResult(np.full((k, 6), np.nan), math.nan, np.full((k, 6, 6), np.nan), False,
                              covariance_joint=np.full((6 * k, 6 * k), np.nan))  # fmt: skip
        floor = 10.0 * self.rig.sensor.noise_uT
        restart = max(floor, 3.0 * self._prev_rms) if math.isfinite(self._prev_rms) else None
        res = self._multi.solve(b, self._prev, restart)
        if self._lost_frames and self._prev is not None and not res["fit_ok"]:  # after a glitch: also cold
            cold = self._multi.solve_cold_matched(b, self._prev)
            res = cold if cold["residual_uT"] < res["residual_uT"] or res["residual_uT"] != res["residual_uT"] else res
        pose, rms = res["pose"], float(res["residual_uT"])
        ok = math.isfinite(sum(pose.ravel().tolist()))
        lost = self._prev is not None and restart is not None and not (ok and rms <= restart)
        if lost and self._lost_frames < MULTI_LOST_FRAMES:
            self._lost_frames += 1  # the track (identities, RMS) stays on the last frame explained
        else:
            self._lost_frames = 0
            self._prev = pose.copy() if ok else None
            self._prev_rms = rms if ok else math.nan
        lo, hi = self._box_lists
        outside = ok and not all(a <= v <= b for c in pose[:, :3].tolist() for v, a, b in zip(c, lo, hi))
        return StepResult(pose, rms, res["covariance"], bool(res["converged"]), bool(res["fit_ok"]), ok, outside,
                          res["covariance_joint"])  # fmt: skip


def _empty(n: int) -> Localization:
    return Localization(
        pose=np.full((n, 6), np.nan),
        residual_uT=np.full(n, np.nan),
        converged=np.zeros(n, dtype=bool),
        iterations=np.zeros(n, dtype=np.int64),
        covariance=np.full((n, 6, 6), np.nan),
        covariance_tangent=np.full((n, 9, 9), np.nan),
        strength=np.full(n, np.nan),
        background_uT=np.full((n, 3), np.nan),
        termination_code=np.full(n, TERMINATIONS.index("non_finite_start"), dtype=np.uint8),  # no usable start
        multistart=np.zeros(n, dtype=bool),
        n_used=np.zeros(n, dtype=np.int64),
        cost=np.full(n, np.nan),
    )


def _put(out: Localization, idx: np.ndarray, res: Localization) -> None:
    for name in ("pose", "residual_uT", "converged", "iterations", "covariance", "covariance_tangent", "strength",
                 "background_uT", "termination_code", "multistart", "n_used"):  # fmt: skip
        getattr(out, name)[idx] = getattr(res, name)
    if res.cost is not None and out.cost is not None:
        out.cost[idx] = res.cost
    if res.chi2 is not None:  # the core's chi-square (source models)
        if out.chi2 is None:
            out.chi2 = np.full(len(out), np.nan)
        out.chi2[idx] = res.chi2


def _load_lut(lut: Any) -> Optional[LookupTable]:
    if lut is None or isinstance(lut, LookupTable):
        return lut
    if isinstance(lut, (str, os.PathLike)):
        if not os.path.exists(lut):
            raise MagrsError(f"lut: {lut}: no such file")
        return LookupTable.load(os.fspath(lut))
    raise MagrsError(f"lut: expected a LookupTable or a .npz path, got {type(lut).__name__}")


def _load_pirnet(pirnet: Any) -> Any:
    if pirnet is None:
        return None
    if isinstance(pirnet, (str, os.PathLike)):
        if not os.path.exists(pirnet):
            raise MagrsError(f"pirnet: {pirnet}: no such file")
        from .learn.pirnet import load_pirnet

        return load_pirnet(os.fspath(pirnet))
    if not hasattr(pirnet, "net") or not hasattr(pirnet, "rig"):
        raise MagrsError(f"pirnet: expected a PIRNet or a .pt path, got {type(pirnet).__name__}")
    return pirnet
