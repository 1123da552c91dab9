"""The hardware-in-the-loop commands of the ``magrs`` CLI.

magrs emulate [PORT] [--trajectory circle|random-walk|static] [--rate HZ] [--magnets K] ...
magrs record PORT --out REC.h5 [--frames N | --seconds S] [--rig RIG.toml] [--reconnect]
magrs track PORT [--model M|model.json] [--pirnet P] [--lut L] [--magnets K] [--out POSES.h5|.csv] [--json] [--view]

:func:`add_serial_commands` adds them to the parser of :mod:`magrs.cli.main`; ``track`` builds its
pipeline with :func:`magrs.cli.pipeline_flags.build_tracker`, so ``--model/--pirnet/--lut`` act as in ``localize``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import IO, Any, Optional

from ..errors import MagrsError
from ..rig import Rig
from .outputs import check_output, write_json

EXIT_PORT = 3
"""Exit status when the port was lost or stalled (the recording is still valid)."""
EXIT_RIG = 2
"""Exit status when the device sends another sensor count than the rig's (nothing recorded)."""
EXIT_SIGNAL = 130
"""Exit status after Ctrl-C / SIGTERM (the recording is still valid)."""


def _rig(args: argparse.Namespace) -> Rig:
    return Rig.load(args.rig) if args.rig else Rig.default()


def _check_outputs(args: argparse.Namespace, out: Optional[str], *inputs: Optional[str]) -> None:
    """``--out`` and ``--stats-json`` checked before the port is opened (neither an input nor the port)."""
    for flag, path in (("--out", out), ("--stats-json", args.stats_json)):
        if path:
            check_output(path, *inputs, args.port, flag=flag)
    if out and args.stats_json and Path(out).resolve() == Path(args.stats_json).resolve():
        raise MagrsError("--out and --stats-json: must be two different files")


def _exit_status(res: Any, cmd: str) -> int:
    if res.reason == "port":
        print(f"magrs {cmd}: error: {res.error}", file=sys.stderr)
        return EXIT_PORT
    if res.reason == "sensors":
        print(f"magrs {cmd}: error: {res.error}", file=sys.stderr)
        return EXIT_RIG
    if res.reason in ("SIGINT", "SIGTERM"):
        return EXIT_SIGNAL
    return 0


def _print_counters(res: Any, stats_json: Any) -> None:
    c = res.counters
    print(f"  counters: {c.summary()}")
    if res.clock.get("offset_s") == res.clock.get("offset_s"):  # not NaN
        print(f"  clock: host - mcu offset {res.clock['offset_s']:.6f} s, drift {res.clock['drift_ppm']:.1f} ppm")
    if stats_json:
        write_json(stats_json, res.as_dict())
        print(f"  wrote {stats_json}")


def cmd_emulate(args: argparse.Namespace) -> int:
    from ..hardware.emulator import Emulator, Faults, run_emulator

    rig = _rig(args)
    fault_seed = args.fault_seed if args.fault_seed is not None else (None if args.seed is None else args.seed + 1)
    faults = Faults(
        bit_flips=args.bit_flips,
        drop_bytes=args.drop_bytes,
        truncate=args.truncate,
        garbage=args.garbage,
        seq_jump=args.seq_jump,
        seed=fault_seed,
    )
    try:
        emu = _emulator(Emulator, rig, args, faults)
    except MagrsError as e:
        raise MagrsError(f"--{e}") if str(e).startswith("magnets:") else e from None
    return run_emulator(
        emu,
        args.port,
        baudrate=args.baud,
        frames=args.frames,
        seconds=args.seconds,
        fault_log=args.fault_log,
        wait=not args.no_wait,
        linger_s=args.linger,
    )


def _emulator(cls: Any, rig: Rig, args: argparse.Namespace, faults: Any) -> Any:
    return cls(
        rig,
        trajectory=args.trajectory,
        rate_hz=args.rate,
        seed=args.seed,
        protocol=args.protocol,
        model=args.model,
        noise_uT=args.noise,
        faults=faults,
        skip=args.skip,
        seq_start=args.seq_start,
        t_start_us=args.t_start_us,
        clock_ppm=args.clock_ppm,
        period_s=args.period,
        magnets=args.magnets,
    )


def cmd_record(args: argparse.Namespace) -> int:
    from ..hardware.record import record

    _check_outputs(args, args.out, args.rig)
    rig = _rig(args)
    res = record(
        args.port,
        args.out,
        rig,
        frames=args.frames,
        seconds=args.seconds,
        protocol=args.protocol,
        baudrate=args.baud,
        stall_timeout=args.stall_timeout,
        reconnect=args.reconnect,
        reconnect_timeout=args.reconnect_timeout,
    )
    how = {
        "SIGINT": "stopped by Ctrl-C",
        "SIGTERM": "stopped by SIGTERM",
        "port": "stopped: port lost",
        "sensors": "stopped: the rig does not match the device",
    }
    ended = how.get(res.reason, "done")
    print(f"{args.out}: recorded {res.frames} frames ({ended}; protocol {res.protocol or 'unknown'})")
    _print_counters(res, args.stats_json)
    return _exit_status(res, "record")


def _display(args: argparse.Namespace) -> Optional[IO[str]]:
    """The terminal for the live status line: stderr, else stdout without ``--json``; none with ``--no-display``."""
    if args.no_display:
        return None
    if sys.stderr.isatty():
        return sys.stderr
    if sys.stdout.isatty() and not args.json:
        return sys.stdout
    return None


def cmd_track(args: argparse.Namespace) -> int:
    from ..hardware.live import track
    from ..hardware.record import latency_stats
    from .pipeline_flags import build_tracker

    _check_outputs(args, args.out, args.rig, args.model, args.lut, args.pirnet)
    rig = _rig(args)
    if args.magnets is None:
        args.magnets = rig.n_magnets  # a rig of K magnets ([[magnets]]) tracks K by default
    tracker = build_tracker(rig, args)  # --model/--pirnet/--lut exactly as magrs localize reads them
    res = track(
        args.port,
        rig,
        tracker=tracker,
        frames=args.frames,
        seconds=args.seconds,
        protocol=args.protocol,
        baudrate=args.baud,
        stall_timeout=args.stall_timeout,
        reconnect=args.reconnect,
        reconnect_timeout=args.reconnect_timeout,
        out=args.out,
        json_out=sys.stdout if args.json else None,
        display=_display(args),
        view=args.view,
        busy_poll=args.busy_poll,
    )
    info = sys.stderr if args.json else sys.stdout
    lat = latency_stats(res.latency_us)
    mags = f", {tracker.n_magnets} magnets" if tracker.n_magnets > 1 else ""
    msg = f"magrs track: {res.frames} frames tracked ({res.reason}; {tracker.label}{mags}, {tracker.frame} frame)"
    if lat.get("n"):
        msg += f"; latency us mean {lat['mean']:.0f} p50 {lat['p50']:.0f} p99 {lat['p99']:.0f} max {lat['max']:.0f}"
    print(msg, file=info)
    print(f"  counters: {res.counters.summary()}", file=info)
    if args.out:
        print(f"  wrote {args.out}", file=info)
    if args.stats_json:
        write_json(args.stats_json, res.as_dict())
    return _exit_status(res, "track")


def _port_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("port", help="serial port: /dev/ttyUSB0, /dev/pts/N, socket://host:port, ... (pyserial URL)")
    p.add_argument("--rig", help="rig TOML (default: the paper's 5x5 rig); its sensor count must match the device")
    p.add_argument("--protocol", choices=("auto", "binary", "text"), default="auto", help="wire protocol")
    p.add_argument("--baud", type=int, default=921600, help="line speed (default 921600)")
    lim = p.add_mutually_exclusive_group()
    lim.add_argument("--frames", type=int, help="stop after N frames")
    lim.add_argument("--seconds", type=float, help="stop after S seconds")
    p.add_argument("--stall-timeout", type=float, default=5.0, help="no data for this long (s) is a stall (default 5)")
    p.add_argument("--reconnect", action="store_true", help="re-open the port after a loss or stall, with backoff")
    p.add_argument("--reconnect-timeout", type=float, help="give up reconnecting after this long (s)")
    p.add_argument("--stats-json", help="also write the counters as JSON")


def add_serial_commands(sub: Any) -> None:
    """Add ``emulate``, ``record`` and ``track`` to the CLI's subparsers."""
    em = sub.add_parser("emulate", help="emulate the microcontroller: stream simulated frames into a port")
    em.add_argument("port", nargs="?", help="where to stream (pyserial URL or device); default: a new pseudo-terminal")
    em.add_argument("--trajectory", choices=("circle", "random-walk", "static"), default="circle")
    em.add_argument("--period", type=float, default=4.0, help="circle period, s")
    em.add_argument("--rate", type=float, default=200.0, help="frames per second (default 200)")
    em.add_argument("--baud", type=int, default=921600)
    lim = em.add_mutually_exclusive_group()
    lim.add_argument("--frames", type=int, help="stop after N frames")
    lim.add_argument("--seconds", type=float, help="stop after S seconds")
    em.add_argument("--seed", type=int, default=0, help="seed of the trajectory and noise")
    em.add_argument("--protocol", choices=("binary", "text"), default="binary")
    em.add_argument("--model", default="dipole", help="source model for the readings (default dipole)")
    em.add_argument("--rig", help="rig TOML (default: the paper's rig)")
    em.add_argument("--noise", type=float, help="noise sigma, uT (default: the rig's)")
    em.add_argument("--skip", type=float, default=0.0, help="probability that a sensor reading is skipped")
    em.add_argument("--bit-flips", type=float, default=0.0, metavar="P", help="per packet: flip one bit")
    em.add_argument("--drop-bytes", type=float, default=0.0, metavar="P", help="per packet: drop bytes")
    em.add_argument("--truncate", type=float, default=0.0, metavar="P", help="per packet: cut it short")
    em.add_argument("--garbage", type=float, default=0.0, metavar="P", help="per packet: a garbage burst after it")
    em.add_argument("--seq-jump", type=float, default=0.0, metavar="P", help="per packet: skip 1-100 seq numbers")
    em.add_argument("--fault-seed", type=int, help="seed of the fault injection (default: --seed + 1)")
    em.add_argument("--fault-log", help="write every injected fault as JSON lines, then a summary line")
    em.add_argument("--seq-start", type=int, default=0, help="first seq (u32)")
    em.add_argument("--t-start-us", type=int, default=0, help="first MCU clock value, us (u32)")
    em.add_argument("--clock-ppm", type=float, default=0.0, help="MCU clock rate error, ppm")
    em.add_argument("--no-wait", action="store_true", help="pseudo-terminal: stream before a reader opens it")
    em.add_argument("--linger", type=float, default=2.0, help="pseudo-terminal: keep it open this long at the end")
    em.add_argument("--magnets", type=int, metavar="K",
                    help="K magnets on separate paths (default: the rig's count; docs/multi.md)")  # fmt: skip
    em.set_defaults(func=cmd_emulate)

    rc = sub.add_parser("record", help="record frames from a serial port into a recording (HDF5)")
    _port_options(rc)
    rc.add_argument("--out", required=True, help="recording to write (HDF5, docs/formats.md section 1)")
    rc.set_defaults(func=cmd_record)

    tr = sub.add_parser("track", help="live magnet poses from a serial port")
    _port_options(tr)
    tr.add_argument(
        "--model",
        default="dipole",
        help="source model: dipole (default), octupole, exact, or a calibrated model.json from magrs diagnose",
    )
    tr.add_argument(
        "--pirnet",
        help="PIRNet model (magrs train): alone, LM on the PIRNet-corrected model; with --lut, checked to match "
        "the table and its stored background used",
    )
    tr.add_argument("--lut", help="lookup table (magrs build-lut) correcting the dipole estimate")
    tr.add_argument("--out", help="poses to write: .csv (incremental) or HDF5 (docs/formats.md section 4)")
    tr.add_argument("--json", action="store_true", help="one JSON object per frame on stdout")
    tr.add_argument("--view", action="store_true", help="live 3D view (matplotlib)")
    tr.add_argument("--no-display", action="store_true", help="no live status line on the terminal")
    tr.add_argument("--busy-poll", action="store_true",
                    help="wait for bytes without sleeping: lower latency, one core kept busy")  # fmt: skip
    tr.add_argument("--magnets", type=int, metavar="K",
                    help="K magnets at once (default: the rig's count; source models only; docs/multi.md)")  # fmt: skip
    tr.set_defaults(func=cmd_track)


__all__ = ["add_serial_commands"]
