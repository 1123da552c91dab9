"""The recorder (magrs.hardware.record, ``magrs record``) over real pseudo-terminals: port loss,
stalls, reconnects, signals, and the emulator's fault log against the counters."""

import contextlib
import json
import os
import re
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

import magrs
from magrs.hardware.emulator import Emulator
from magrs.hardware.port import SerialReader
from magrs.hardware.record import record

from ._support import emulator, magrs_cmd, open_pty, wait_until_created, writer

serial = pytest.importorskip("serial")


def test_record_survives_port_loss_with_a_valid_file(tmp_path):
    rig = magrs.Rig.default()
    master, slave, name = open_pty()
    emu = Emulator(rig, rate_hz=1000, seed=4)
    rd = SerialReader(name, rig=rig)
    os.close(slave)

    unplug = threading.Event()

    def feed():  # the only thread that writes to or closes `master` (another could reuse its number)
        write = writer(master)

        def until_unplugged(data):
            if unplug.is_set():
                raise OSError("unplugged")
            write(data)

        with contextlib.suppress(OSError):  # the plug gets pulled under it
            emu.stream(until_unplugged, frames=5000)
        os.close(master)

    def pull_the_plug():  # mid-stream, once some frames are in
        while rd.counters.frames < 300:
            time.sleep(0.01)
        unplug.set()

    for fn in (feed, pull_the_plug):
        threading.Thread(target=fn, daemon=True).start()
    out = tmp_path / "rec.h5"
    res = record(name, out, rig, reader=rd)
    rd.close()
    assert res.reason == "port" and name in res.error and "lost" in res.error
    rec = magrs.read_recording(out)
    assert rec.n_frames == res.frames == res.counters.frames >= 300
    assert np.all(np.diff(rec.t) > 0)
    assert rec.source == "measured"


def test_record_reports_a_stall(tmp_path):
    master, slave, name = open_pty()
    t0 = time.monotonic()
    res = record(name, tmp_path / "r.h5", magrs.Rig.default(), stall_timeout=0.3)
    assert res.reason == "port" and "stalled" in res.error and "0.3 s" in res.error
    assert 0.25 < time.monotonic() - t0 < 3
    assert magrs.read_recording(tmp_path / "r.h5").n_frames == 0
    os.close(master)
    os.close(slave)


def test_record_reconnects_to_the_same_path(tmp_path):
    """The device vanishes and reappears behind the same path (a symlink, as a
    udev rule gives): --reconnect picks it up and counts the frames in between."""
    rig = magrs.Rig.default()
    link = tmp_path / "magrs-port"
    m1, s1, n1 = open_pty()
    os.symlink(n1, link)
    rd = SerialReader(str(link), rig=rig, reconnect=True, reconnect_timeout=10)
    os.close(s1)

    def device():
        Emulator(rig, rate_hz=1000, seed=1).stream(writer(m1), frames=200)
        while rd.counters.frames < 200:
            time.sleep(0.01)
        os.close(m1)
        time.sleep(0.3)
        m2, s2, n2 = open_pty()
        os.symlink(n2, tmp_path / "tmp-link")
        os.replace(tmp_path / "tmp-link", link)
        while rd.counters.reconnects < 1:
            time.sleep(0.01)
        Emulator(rig, rate_hz=1000, seed=2, seq_start=1000).stream(writer(m2), frames=200)
        time.sleep(1.0)
        os.close(m2)
        os.close(s2)

    th = threading.Thread(target=device, daemon=True)
    th.start()
    out = tmp_path / "rec.h5"
    res = record(str(link), out, rig, frames=400, reader=rd)
    rd.close()
    th.join(timeout=10)
    c = res.counters
    assert (res.reason, res.frames, c.reconnects, c.lost_frames) == ("frames", 400, 1, 800)
    rec = magrs.read_recording(out)
    assert rec.n_frames == 400


def _recorded(stdout):
    m = re.search(r"recorded (\d+) frames", stdout)
    c = re.search(r"counters: (.*)", stdout)
    assert m and c, stdout
    return int(m.group(1)), dict(kv.split("=") for kv in c.group(1).split())


def test_record_sigint_leaves_every_frame_received(tmp_path):
    out = tmp_path / "rec.h5"
    with emulator("--rate", "200") as (_emu, port):
        rec = subprocess.Popen(magrs_cmd("record", port, "--out", str(out)), stdout=subprocess.PIPE, text=True)
        wait_until_created(out)  # the recorder has the port open (its start-up is slow on a busy machine)
        time.sleep(1.0)
        rec.send_signal(signal.SIGINT)
        stdout, _ = rec.communicate(timeout=20)
    assert rec.returncode == 130, stdout
    assert "stopped by Ctrl-C" in stdout
    n, counters = _recorded(stdout)
    r = magrs.read_recording(out)
    assert r.n_frames == n == int(counters["frames"]) > 100
    assert int(counters["lost_frames"]) == 0
    assert np.allclose(np.diff(r.t), 0.005)
    assert r.B.shape == (n, 25, 3) and r.source == "measured"


def test_record_port_lost_gives_a_clear_error_and_a_valid_file(tmp_path):
    out = tmp_path / "rec.h5"
    with emulator("--rate", "500") as (emu, port):
        rec = subprocess.Popen(
            magrs_cmd("record", port, "--out", str(out)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        wait_until_created(out)
        time.sleep(0.6)
        emu.kill()  # the device vanishes mid-stream
        stdout, stderr = rec.communicate(timeout=20)
    assert rec.returncode == 3, (stdout, stderr)
    assert f"serial port {port}: lost" in stderr and "Traceback" not in stderr
    n, _ = _recorded(stdout)
    assert magrs.read_recording(out).n_frames == n > 100


def test_emulate_fault_log_matches_the_recorder_counters(tmp_path):
    log = tmp_path / "faults.jsonl"
    stats = tmp_path / "stats.json"
    out = tmp_path / "rec.h5"
    faults = ["--bit-flips", "0.03", "--drop-bytes", "0.03", "--truncate", "0.03", "--garbage", "0.03"]
    with emulator(
        "--rate", "1000", "--frames", "1500", "--linger", "0.5", "--seq-jump", "0.01", *faults, "--fault-log", str(log)
    ) as (
        emu,
        port,
    ):
        # the emulator closes its pseudo-terminal when done: the recorder then stops on the port loss
        p = subprocess.run(
            magrs_cmd("record", port, "--out", str(out), "--stats-json", str(stats)),
            capture_output=True,
            text=True,
            timeout=30,
        )
        emu.wait(timeout=10)
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    summary = lines[-1]["summary"]
    faults_logged = [x["fault"] for x in lines[:-1]]
    assert faults_logged.count("bit_flip") == summary["bit_flips"] > 0
    expected = summary["expected_counters"]
    got = json.loads(stats.read_text())["counters"]
    assert {k: got[k] for k in expected} == expected, p.stdout + p.stderr
    assert magrs.read_recording(out).n_frames == expected["frames"] == summary["intact"]
