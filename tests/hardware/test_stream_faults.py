"""Frames that do not fit the stream (issue 13): another sensor count mid-stream, a text header
changing n_sensors, a text value >= 2^63, a packet LSB of 0, NaN or < 0. Each is dropped and
counted by kind; every good frame is kept, in the decoder, through `magrs record` and `magrs track`."""

import json
import os
import subprocess
import threading
import time

import numpy as np
import pytest

import magrs
from magrs.hardware.port import Acquisition
from magrs.hardware.protocol import encode_packet

from ._support import magrs_cmd, open_pty, wait_until_created, writer

serial = pytest.importorskip("serial")


def _counts(n, k):
    return np.full((n, 3), 30 * (k % 50 + 1), np.int16)


def _binary_stream(n_good=40, n=25):
    """(wire bytes, seqs of the good frames): good packets of ``n`` sensors with, in between,
    CRC-valid packets of 10 and 30 sensors and packets with LSB 0, NaN, -1 and inf."""
    wire, good = b"", []
    lsb = 100.0 / 3000.0
    seq = 0
    for k in range(n_good):
        wire += encode_packet(seq, seq * 250, lsb, _counts(n, k))
        good.append(seq)
        seq += 1
        if k % 4 == 1:  # another board / a restarted firmware: other sensor counts, own seq
            wire += encode_packet(7000 + k, 0, lsb, _counts(10, k)) + encode_packet(9000 + k, 0, lsb, _counts(30, k))
        if k % 4 == 3:  # a bad LSB: the readings would be zeros, NaN or sign-flipped
            for bad in (0.0, float("nan"), -lsb, float("inf")):
                wire += encode_packet(seq, seq * 250, bad, _counts(n, k))
                seq += 1  # these frames are lost to the stream: the seq gap shows it
    return wire, good


def test_acquisition_drops_and_counts_misfit_packets_and_keeps_every_good_one():
    wire, good = _binary_stream()
    acq = Acquisition("binary", n_sensors=25)
    frames = []
    for i in range(0, len(wire), 97):  # in arbitrary reads: nothing lost at read boundaries
        frames += acq.feed(wire[i : i + 97])
    assert [f.seq for f in frames] == good
    c = acq.counters
    assert (c.frames, c.sensor_mismatch, c.bad_lsb) == (40, 20, 40)
    assert (c.crc_failures, c.framing_errors, c.seq_resets) == (0, 0, 0)
    assert all(f.B.shape == (25, 3) and np.all(f.B > 0) for f in frames)


def test_acquisition_without_a_rig_keeps_the_first_frames_sensor_count():
    lsb = 0.1
    acq = Acquisition("binary")
    wire = encode_packet(0, 0, lsb, _counts(4, 0)) + encode_packet(1, 1, lsb, _counts(5, 0))
    wire += encode_packet(2, 2, lsb, _counts(4, 0))
    assert [f.seq for f in acq.feed(wire)] == [0, 2]
    assert acq.counters.sensor_mismatch == 1 and acq.mismatch_n == 5


def _text_stream():
    """(text bytes, seqs of the good lines): a header changing n_sensors to 3 and back, and
    values >= 2^63 (which overflow int64) and beyond 2^64."""
    line = lambda seq, n: (f"{seq},{seq * 5000}," + ",".join(["100"] * 3 * n) + "\n").encode()  # noqa: E731
    out, good = b"# magrs text v1 n_sensors=2 lsb_uT=0.05\n", []
    for seq in range(30):
        out += line(seq, 2)
        good.append(seq)
    out += b"# magrs text v1 n_sensors=3 lsb_uT=0.05\n" + line(30, 3) + line(31, 3)
    out += b"# magrs text v1 n_sensors=2 lsb_uT=0.05\n"
    out += f"32,0,{2**63},1,2,3,4,5\n33,0,1,{-(2**64)},2,3,4,5\n".encode()
    for seq in range(34, 60):
        out += line(seq, 2)
        good.append(seq)
    return out, good


def test_text_header_changing_n_sensors_and_huge_values_are_dropped():
    data, good = _text_stream()
    acq = Acquisition("text", n_sensors=2)
    frames = acq.feed(data)
    assert [f.seq for f in frames] == good
    c = acq.counters
    assert (c.frames, c.sensor_mismatch, c.framing_errors) == (56, 2, 2)


def _feed_pty(master, data, chunk=400):
    """Write ``data`` into the pty in small pieces (a device streaming), then hold it open."""
    w = writer(master)
    for i in range(0, len(data), chunk):
        w(data[i : i + chunk])
        time.sleep(0.002)


def _run_record(tmp_path, data, *extra, rig=None):
    master, slave, name = open_pty()
    out, stats = tmp_path / "rec.h5", tmp_path / "stats.json"
    args = list(extra)
    if rig is not None:
        rig.save(tmp_path / "rig.toml")
        args += ["--rig", str(tmp_path / "rig.toml")]
    p = subprocess.Popen(
        magrs_cmd("record", name, "--out", str(out), "--stats-json", str(stats), "--stall-timeout", "1.5", *args),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_until_created(out)
    time.sleep(0.3)  # the recorder flushed its input on open
    th = threading.Thread(target=_feed_pty, args=(master, data), daemon=True)
    th.start()
    stdout, stderr = p.communicate(timeout=60)  # ends on the stall after the stream
    th.join()
    os.close(master)
    os.close(slave)
    return p, stdout, stderr, out, stats


def test_record_keeps_every_good_frame_around_misfit_packets(tmp_path):
    wire, good = _binary_stream(200)
    p, stdout, stderr, out, stats = _run_record(tmp_path, wire)
    assert p.returncode == 3 and "stalled" in stderr and "Traceback" not in stderr, stderr
    rec = magrs.read_recording(out)
    assert rec.n_frames == 200, stdout
    assert np.allclose(np.diff(rec.t), 250e-6 * np.diff(good))  # the t of exactly the good frames
    got = json.loads(stats.read_text())["counters"]
    assert (got["frames"], got["sensor_mismatch"], got["bad_lsb"]) == (200, 100, 200)
    assert "sensor_mismatch=100" in stdout
    attrs = json.loads(magrs.io.h5py.File(out, "r").attrs["acquisition"])
    assert attrs["counters"]["sensor_mismatch"] == 100


def test_record_text_stream_with_a_header_changing_n_sensors(tmp_path):
    data, good = _text_stream()
    p, _, stderr, out, stats = _run_record(tmp_path, data, "--protocol", "text", rig=magrs.Rig.grid(1, 2, 10.0))
    assert p.returncode == 3 and "Traceback" not in stderr, stderr
    rec = magrs.read_recording(out)
    assert rec.n_frames == len(good) == 56
    got = json.loads(stats.read_text())["counters"]
    assert (got["sensor_mismatch"], got["framing_errors"]) == (2, 2)


def test_record_with_the_wrong_rig_stops_with_a_clear_message(tmp_path):
    wire = b"".join(encode_packet(k, k * 250, 0.05, _counts(10, k)) for k in range(100))
    p, stdout, stderr, out, stats = _run_record(tmp_path, wire)
    assert p.returncode == 2, (stdout, stderr)
    assert "the device sends 10 sensors per frame but the rig has 25" in stderr and "Traceback" not in stderr
    assert json.loads(stats.read_text())["reason"] == "sensors"
    assert magrs.read_recording(out).n_frames == 0


def test_track_keeps_going_past_misfit_packets(tmp_path):
    wire, _ = _binary_stream(60)
    master, slave, name = open_pty()
    out = tmp_path / "poses.csv"
    p = subprocess.Popen(
        magrs_cmd("track", name, "--out", str(out), "--stall-timeout", "1.5", "--no-display", "--busy-poll"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_until_created(out)
    time.sleep(0.3)
    _feed_pty(master, wire)
    stdout, stderr = p.communicate(timeout=60)
    os.close(master)
    os.close(slave)
    assert p.returncode == 3 and "Traceback" not in stderr, stderr
    assert "60 frames tracked" in stdout and "sensor_mismatch=30" in stdout and "bad_lsb=60" in stdout
    assert len(out.read_text().splitlines()) == 61
