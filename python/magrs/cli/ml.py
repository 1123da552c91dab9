"""The PIRNet commands: ``train``, ``build-lut``, ``evaluate``, ``demo``, and
the ``--pirnet/--lut`` options of ``localize`` (which runs them through the
pipeline, :class:`magrs.Tracker`, in :mod:`magrs.cli.main`).

Only argument parsing and printing live here: the evaluation is
:mod:`magrs.evaluate.table`, the demo :mod:`magrs.evaluate.demo`, the table
build :func:`magrs.evaluate.lut_build.build_lut_for`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MagrsError
from ..evaluate.demo import DEMO_PHYSICS_SHARE, new_demo_dir, run_demo
from ..evaluate.lut_build import build_lut_for
from ..evaluate.table import evaluate, format_table
from ..io import read_recording
from ..pipeline import Tracker
from ..solve.lut import LookupTable
from .outputs import check_output, check_output_folder

EVALUATE_OUTPUTS = (
    "table1.json",
    "fig4_positions_baseline.png",
    "fig5_errors_baseline.png",
    "fig6_positions_pirnet_lut.png",
    "fig7_errors_pirnet_lut.png",
    "fig8_dynamic.png",
    "fig9_speed.png",
)
"""The files ``magrs evaluate`` writes into ``--out-dir`` (each checked before any work)."""


def _err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _one_magnet(rec: Any, flag: str, path: str) -> Any:
    """``rec`` when it holds one magnet, else the one-line refusal of PIRNet and evaluate (docs/multi.md)."""
    k = rec.pose.shape[1] if rec.pose is not None and rec.pose.ndim == 3 else rec.rig.n_magnets
    if k > 1:
        raise MagrsError(f"{flag} {path}: {k} magnets; PIRNet, its lookup table and evaluate take one (docs/multi.md)")
    return rec


def _sim_from_file(path: str) -> tuple[np.ndarray, np.ndarray]:
    rec = _one_magnet(read_recording(path), "--sim", path)
    if rec.pose is None:
        raise MagrsError(f"--sim {path}: the simulated set needs reference poses (/frames/pose)")
    return rec.pose, rec.B


def cmd_train(args: argparse.Namespace) -> int:
    """``magrs train``: pretrain + fine-tune a PIRNet (dipole base, or ``--model`` calibrated base)."""
    from ..learn.pirnet import PIRNetConfig
    from ..learn.train import TrainConfig, train_pirnet

    check_output(args.out, args.real, args.sim, args.model)
    rec = _one_magnet(read_recording(args.real), "--real", args.real)
    sim = _sim_from_file(args.sim) if args.sim else None
    base = None
    if args.model:
        from ..physics.model import CalibratedModel

        base = CalibratedModel.load(args.model)
        Tracker(rec.rig, model=base)  # a model.json of another rig: a clear error now
    elif args.no_pretrain:
        raise MagrsError("--no-pretrain: only with --model DIR/model.json (the calibrated base)")
    cfg = TrainConfig(seed=args.seed, max_seconds=args.seconds, lam=args.lam, threads=args.threads,
                      pretrain_calibrated=not args.no_pretrain)  # fmt: skip
    mc = PIRNetConfig(arch=args.arch)  # auto: the grid CNN when the rig has a grid, else the point set
    model, hist = train_pirnet(rec, sim, model_config=mc, config=cfg, progress=not args.quiet, log=_err, base=base)
    model.save(args.out)
    alone = "dipole" if base is None else "calibrated physics"
    print(
        f"wrote {args.out}: {model.arch} network, {model.n_parameters()} parameters, base {model.base_name}, "
        f"validation RMS "
        f"{hist.best_val_rms_uT:.3f} uT ({alone} alone {hist.baseline_val_rms_uT:.3f} uT), {hist.seconds:.0f} s"
    )
    return 0


def cmd_build_lut(args: argparse.Namespace) -> int:
    """``magrs build-lut``: the lookup table of a PIRNet."""
    from ..learn.pirnet import load_pirnet

    check_output(args.out, args.pirnet)
    model = load_pirnet(args.pirnet)
    t0 = time.perf_counter()
    lut = build_lut_for(model, step_mm=args.step_mm, n_orientations=args.orientations, progress=True)
    lut.save(args.out)
    nx, ny, nz, no = lut.shape
    print(
        f"wrote {args.out}: {nx}x{ny}x{nz} positions x {no} orientations ({lut.model}) "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0


def _load_networks(args: argparse.Namespace) -> tuple[Any, Any]:
    """The ``--pirnet`` (dipole base) and ``--pirnet-physics`` (calibrated base) models, each checked."""
    if not (args.pirnet or args.pirnet_physics):
        return None, None
    from ..learn.pirnet import load_pirnet, require_torch

    model = load_pirnet(args.pirnet) if args.pirnet else None
    phys_model = load_pirnet(args.pirnet_physics) if args.pirnet_physics else None
    require_torch().set_num_threads(1)
    if model is not None and model.base is not None:
        raise MagrsError(f"--pirnet {args.pirnet}: trained on a calibrated base; pass it as --pirnet-physics")
    if phys_model is not None and phys_model.base is None:
        raise MagrsError(
            f"--pirnet-physics {args.pirnet_physics}: trained on the dipole base "
            "(train it with magrs train --model DIR/model.json), or pass it as --pirnet"
        )
    return model, phys_model


def _load_tables(args: argparse.Namespace) -> tuple[LookupTable, Any]:
    """The ``--lut`` (dipole LM) and ``--lut-physics`` (calibrated LM) tables, each checked."""
    lut = LookupTable.load(args.lut)
    if lut.base_model is not None:
        raise MagrsError(f"--lut {args.lut}: a physics + PIRNet table; pass it as --lut-physics")
    phys_lut = LookupTable.load(args.lut_physics) if args.lut_physics else None
    if phys_lut is not None and phys_lut.base_model is None:
        raise MagrsError(
            f"--lut-physics {args.lut_physics}: a table for the dipole LM (build it from a physics + PIRNet model)"
        )
    return lut, phys_lut


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``magrs evaluate``: Table I, the dynamic and speed experiments, the figures."""
    inputs = (args.test, args.lut, args.pirnet, args.dynamic, args.model, args.pirnet_physics, args.lut_physics)
    check_output_folder(args.out_dir, EVALUATE_OUTPUTS, *inputs)
    test = _one_magnet(read_recording(args.test), "test", args.test)
    model, phys_model = _load_networks(args)
    lut, phys_lut = _load_tables(args)
    dyn = _one_magnet(read_recording(args.dynamic), "--dynamic", args.dynamic) if args.dynamic else None
    physics = None
    if args.model:
        from ..physics.model import CalibratedModel

        physics = CalibratedModel.load(args.model)
    out = Path(args.out_dir)
    res = evaluate(test, lut, model, dynamic=dyn, out_dir=out, physics=physics, physics_pirnet=phys_model,
                   physics_lut=phys_lut, log=_err)  # fmt: skip
    print(format_table(res))
    print(f"figures and table1.json in {out}/")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """``magrs demo``: the whole method end to end; without ``--out-dir`` into a fresh directory."""
    if args.out_dir:
        check_output_folder(args.out_dir, ("table1.json",))
    out = Path(args.out_dir) if args.out_dir else new_demo_dir()
    _err(f"magrs demo: writing into {out}/")
    res = run_demo(out, seconds=args.seconds, physics_share=args.physics_share, log=_err)
    print()
    print("TABLE I (measured-like test set, 147 poses x 5 frames)")
    print(format_table(res))
    print(
        f"demo finished in {res['demo_seconds']:.0f} s; figures (fig4-fig9 PNG), table1.json, model and table in {out}/"
    )
    return 0


def _add_train(sub: Any) -> None:
    tr = sub.add_parser("train", help="train PIRNet: pretrain on the simulated set, fine-tune on a measured recording")
    tr.add_argument("--real", required=True, help="measured recording with reference poses (and /frames/config)")
    tr.add_argument("--out", required=True, help="model file to write (.pt)")
    tr.add_argument("--sim", help="simulated set (recording with poses); default: generated for the rig")
    tr.add_argument(
        "--model",
        help="calibrated model of magrs diagnose (DIR/model.json) as the base: physics + PIRNet learns its residual "
        "(raw readings; pretraining on data simulated from the calibrated model)",
    )
    tr.add_argument(
        "--no-pretrain",
        action="store_true",
        help="with --model: skip the pretraining and fine-tune for the whole budget",
    )
    tr.add_argument(
        "--arch",
        choices=("auto", "grid", "pointset"),
        default="auto",
        help="network: the grid CNN (needs a sensor grid, any order) or the point-set network (any layout); "
        "auto: grid when the rig has one, else point set",
    )
    tr.add_argument("--seconds", type=float, default=270.0, help="training time budget (s)")
    tr.add_argument("--lam", type=float, default=0.02, help="weight of the divergence term (lambda of eq. 11)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    tr.add_argument("--quiet", action="store_true", help="no progress bars")
    tr.set_defaults(func=cmd_train)


def _add_build_lut(sub: Any) -> None:
    bl = sub.add_parser("build-lut", help="build the pose-correction lookup table from a PIRNet model")
    bl.add_argument(
        "--pirnet",
        required=True,
        help="model file (.pt); one trained with --model gives a physics + PIRNet table (calibrated-model LM)",
    )
    bl.add_argument("--out", required=True, help="table to write (.npz)")
    bl.add_argument("--step-mm", type=float, default=20.0, help="grid step (mm)")
    bl.add_argument("--orientations", type=int, default=144, help="orientation slots (Fibonacci sphere)")
    bl.set_defaults(func=cmd_build_lut)


def _add_evaluate(sub: Any) -> None:
    ev = sub.add_parser(
        "evaluate", help="Table I: baseline vs PIRNet (LUT, direct) vs calibrated physics vs physics + PIRNet"
    )
    ev.add_argument("test", help="test recording with reference poses")
    ev.add_argument("--lut", required=True, help="lookup table (.npz) of a dipole-base PIRNet")
    ev.add_argument("--pirnet", help="dipole-base model (.pt) for the direct variant")
    ev.add_argument("--dynamic", help="tracked trajectory recording with reference poses (III-D)")
    ev.add_argument("--out-dir", default="magrs-evaluate", help="where figures and table1.json go")
    ev.add_argument("--model", help="also the calibrated physics of magrs diagnose (DIR/model.json)")
    ev.add_argument(
        "--pirnet-physics",
        help="physics + PIRNet model (.pt, magrs train --model): LM on calibrated + its correction "
        "(its base is the calibrated model when --model is not given)",
    )
    ev.add_argument("--lut-physics", help="physics + PIRNet lookup table (.npz, build-lut of a --pirnet-physics model)")
    ev.set_defaults(func=cmd_evaluate)


def _add_demo(sub: Any) -> None:
    de = sub.add_parser("demo", help="the whole method end to end on a simulated measured-like rig")
    de.add_argument(
        "--out-dir",
        default=None,
        help="where recordings, model, table and figures go (default: a new magrs-demo-* folder in the temp "
        "directory, named in the output)",
    )
    de.add_argument("--seconds", type=float, default=270.0, help="training time budget of both networks (s)")
    de.add_argument(
        "--physics-share",
        type=float,
        default=DEMO_PHYSICS_SHARE,
        help="share of --seconds for the physics + PIRNet network (0: skip it)",
    )
    de.set_defaults(func=cmd_demo)


def add_pirnet_commands(sub: Any) -> None:
    """Add ``train``, ``build-lut``, ``evaluate``, ``demo`` and the
    ``--pirnet/--lut`` options of ``localize`` to the CLI's subparsers."""
    _add_train(sub)
    _add_build_lut(sub)
    _add_evaluate(sub)
    _add_demo(sub)
    lo = sub.choices.get("localize")
    if lo is not None:
        lo.add_argument("--pirnet", help="PIRNet model (.pt): LM on the corrected model unless --lut is given")
        lo.add_argument("--lut", help="lookup table (.npz): correct the dipole estimates")
