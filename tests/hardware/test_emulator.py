"""The microcontroller emulator (magrs.hardware.emulator) and ``magrs emulate``."""

import json
import os
import threading
import time
import tty

import numpy as np
import pytest

import magrs
from magrs.hardware.emulator import CIRCLE_RADIUS_MM, Emulator, Faults, PtyPort
from magrs.hardware.port import Acquisition, SerialReader
from magrs.hardware.protocol import STATUS_OVERFLOW, STATUS_READY, STATUS_SKIPPED

from ._support import emulator

pytest.importorskip("serial")


def test_readings_are_the_simulated_field_quantised():
    rig = magrs.Rig.default()
    emu = Emulator(rig, trajectory="circle", noise_uT=0.0, seed=1)
    fr = [f for f, _ in emu.packets(20)]
    poses = np.array([f.pose for f in fr])
    assert np.allclose(np.hypot(poses[:, 0], poses[:, 1]), CIRCLE_RADIUS_MM) and np.allclose(poses[:, 2], 100.0)
    b = magrs.simulate(rig, poses)
    counts = np.array([f.counts for f in fr])
    assert np.array_equal(counts, np.rint(b / rig.sensor.lsb_uT).astype(np.int16))
    assert [f.seq for f in fr] == list(range(20))
    assert [f.t_us for f in fr] == [5000 * k for k in range(20)]


def test_noise_saturation_and_skips():
    rig = magrs.Rig.default()
    rig.sensor.range_uT = 100.0
    emu = Emulator(rig, trajectory="static", seed=2, skip=0.1)
    fr = [f for f, _ in emu.packets(200)]
    counts = np.array([f.counts for f in fr]).astype(float)
    status = np.array([f.status for f in fr])
    ok = status == STATUS_READY
    rc = round(100.0 / rig.sensor.lsb_uT)
    assert np.abs(counts).max() <= rc
    over = (status & STATUS_OVERFLOW) != 0
    assert over.any() and np.all(np.abs(counts[over]).max(axis=1) == rc)
    assert np.mean(status == STATUS_SKIPPED) == pytest.approx(0.1, abs=0.03)
    # the noise: readings of a static magnet scatter with the rig's sigma
    x = np.where(ok, counts[:, :, 0], np.nan)
    keep = ok.mean(axis=0) > 0.8  # sensors that are not saturated
    sd = np.nanstd(x[:, keep], axis=0) * rig.sensor.lsb_uT
    assert keep.sum() >= 3 and np.median(sd) == pytest.approx(rig.sensor.noise_uT, rel=0.3)


def test_same_seed_same_readings_with_or_without_faults():
    rig = magrs.Rig.default()
    a = [f.counts for f, _ in Emulator(rig, seed=4).packets(50)]
    b = [f.counts for f, _ in Emulator(rig, seed=4, faults=Faults(bit_flips=0.5, seed=1)).packets(50)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_fault_rates_are_checked():
    with pytest.raises(magrs.MagrsError, match="at most one corruption"):
        Emulator(magrs.Rig.default(), faults=Faults(bit_flips=0.6, truncate=0.6))
    with pytest.raises(magrs.MagrsError, match="trajectory"):
        Emulator(magrs.Rig.default(), trajectory="square")
    with pytest.raises(magrs.MagrsError, match="unknown model"):
        Emulator(magrs.Rig.default(), model="octopus")


def test_random_walk_stays_in_the_workspace():
    rig = magrs.Rig.default()
    fr = [f for f, _ in Emulator(rig, trajectory="random-walk", seed=3, rate_hz=100).packets(3000)]
    p = np.array([f.pose for f in fr])
    lo, hi = rig.workspace.as_array()
    assert np.all(p[:, :3] >= lo) and np.all(p[:, :3] <= hi)
    assert np.allclose(np.linalg.norm(p[:, 3:], axis=1), 1.0)
    assert np.ptp(p[:, 0]) > 40  # it does wander


def test_pacing_holds_200hz_on_a_deadline_schedule():
    emu = Emulator(magrs.Rig.default(), rate_hz=200.0, seed=0)
    stamps = []
    rep = emu.stream(lambda b: stamps.append(time.perf_counter()), frames=400)
    dt = np.diff(stamps)
    assert rep.rate_hz == pytest.approx(200.0, rel=2e-3)
    assert (stamps[-1] - stamps[0]) == pytest.approx(399 / 200.0, abs=0.01)  # no drift over the run
    assert np.median(dt) == pytest.approx(0.005, abs=3e-4)


def test_pty_port_waits_for_a_reader_and_counts_unheard_frames():
    pty = PtyPort()
    try:
        assert not pty.connected()
        emu = Emulator(magrs.Rig.default(), rate_hz=500, seed=0)
        stop = threading.Event()
        got = []

        def device():
            emu.stream(pty.write, frames=600, connected=pty.connected, stop=stop)

        th = threading.Thread(target=device)
        th.start()
        time.sleep(0.3)  # ~150 frames nobody hears
        with SerialReader(pty.name) as rd:
            t_end = time.monotonic() + 10
            while th.is_alive() and time.monotonic() < t_end:
                got += rd.read()
            got += rd.read()
        th.join()
        rep = emu.report
        assert rep.unheard > 50 and rep.packets + rep.unheard == 600
        assert len(got) >= rep.packets - 5  # a packet or two may go before the reader's open-time flush
        assert rd.counters.crc_failures == rd.counters.framing_errors == 0
    finally:
        pty.close()


def test_text_protocol_over_a_pty_with_auto_detection():
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    rig = magrs.Rig.default()
    emu = Emulator(rig, protocol="text", seed=5, rate_hz=1000, faults=Faults(bit_flips=0.05, garbage=0.05, seed=2))
    with SerialReader(name, rig=rig) as rd:

        def write(b):
            view = memoryview(b)
            while view:
                view = view[os.write(master, view) :]

        th = threading.Thread(target=emu.stream, args=(write,), kwargs={"frames": 500, "realtime": False})
        th.start()
        frames = []
        t_end = time.monotonic() + 20
        while (th.is_alive() or len(frames) < emu.report.intact) and time.monotonic() < t_end:
            frames += rd.read()
        th.join()
    os.close(master)
    os.close(slave)
    assert rd.protocol == "text"
    exp = emu.report.expected_counters()
    got = rd.counters.as_dict()
    assert {k: got[k] for k in exp} == exp
    assert [f.seq for f in frames] == emu.report.intact_seqs


def test_acquisition_of_emulated_circle_localises(tmp_path):
    rig = magrs.Rig.default()
    emu = Emulator(rig, trajectory="circle", seed=0)
    pk = emu.packets(100)
    acq = Acquisition("binary", range_uT=rig.sensor.range_uT)
    frames = [f for _, b in pk for f in acq.feed(b)]
    res = magrs.localize(np.stack([f.B for f in frames]), rig, track=True)
    pe, _ = magrs.pose_errors(res.pose, np.array([f.pose for f, _ in pk]))
    assert pe.mean() < 0.5


def test_emulate_fault_log_lines(tmp_path):
    log = tmp_path / "f.jsonl"
    with emulator("--frames", "50", "--rate", "500", "--bit-flips", "0.2", "--fault-log", str(log), "--no-wait") as (
        p,
        _port,
    ):
        p.wait(timeout=20)
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert "summary" in lines[-1] and lines[-1]["summary"]["packets"] + lines[-1]["summary"]["unheard"] == 50


def test_emulate_stops_on_sigterm_while_its_reader_holds_the_port_without_reading():
    # a tracker that falls behind (or hangs) fills the pseudo-terminal's buffer; the emulator
    # must still stop on SIGTERM instead of blocking in its write for ever
    with emulator("--rate", "2000") as (p, port):
        fd = os.open(port, os.O_RDONLY | os.O_NOCTTY)  # open, never read
        try:
            t_end = time.monotonic() + 20
            while time.monotonic() < t_end and not _pty_full(fd):
                time.sleep(0.1)
            assert _pty_full(fd), "the emulator never filled the reader's buffer"
            time.sleep(0.3)  # now it waits on a full buffer
            p.terminate()
            assert p.wait(timeout=5) == 0
            assert "packets" in p.stderr.read()
        finally:
            os.close(fd)


def _pty_full(fd: int) -> bool:
    import fcntl
    import struct
    import termios

    n = struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
    return n >= 4000  # Linux holds 4 KiB or more unread before the writer has to wait


def _signalled_emulators(runs: int, seed: int, longest_s: float, send):  # type: ignore[no-untyped-def]
    """``runs`` times: a ``magrs emulate`` at 1 kHz read by a live reader for a random 0.05 s to
    ``longest_s``, then ``send(process, rng)``; yields each process's exit status (5 s at most)."""
    import random

    rng = random.Random(seed)
    for _ in range(runs):
        with emulator("--rate", "1000") as (p, port):
            with SerialReader(port) as rd:
                t_end = time.monotonic() + rng.uniform(0.05, longest_s)
                while time.monotonic() < t_end:
                    rd.read()
                expected = send(p, rng)
                yield p.wait(timeout=5), expected


def test_emulate_stops_on_sigterm_at_any_moment_of_its_loop():
    """SIGTERM at 25 random moments of a running ``magrs emulate`` (read by a live reader): each run
    ends within 5 s, with exit status 0. Its handler sets the stop event while the main thread may be
    anywhere in its pacing, port-waiting or write loops (none of which may hold the event's lock)."""

    def send(p, rng):  # type: ignore[no-untyped-def]
        p.terminate()
        return (0,)  # (stopped within the reader's settle time: no summary)

    for status, expected in _signalled_emulators(25, 3, 0.4, send):
        assert status in expected


def test_emulate_stops_on_two_quick_signals():
    """Two signals 0-2 ms apart (a double Ctrl-C, or SIGINT then timeout's SIGTERM), 15 times at
    random moments of a running, read ``magrs emulate``: each run ends within 5 s (the second
    handler may run inside the first one's ``stop.set()``: a lock there would hang), with exit
    status 0, or the second signal's default outcome when it came after the handlers were restored."""
    import signal

    def send(p, rng):  # type: ignore[no-untyped-def]
        p.send_signal(signal.SIGINT)
        time.sleep(rng.uniform(0.0, 0.002))
        second = rng.choice([signal.SIGINT, signal.SIGTERM])
        p.send_signal(second)
        # 0, or the second signal's own outcome once the handlers are restored: killed by it,
        # or the CLI's 130 for a KeyboardInterrupt
        return (0, 130, -second)

    for status, expected in _signalled_emulators(15, 7, 0.3, send):
        assert status in expected
