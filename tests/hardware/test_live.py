"""Live tracking (magrs.hardware.live, ``magrs track``) through the pipeline, over real pseudo-terminals."""

import json
import os
import subprocess
import threading
import time

import numpy as np
import pytest

import magrs
from magrs.hardware.emulator import Emulator
from magrs.hardware.live import live_pipeline, step_frame, track
from magrs.hardware.port import Frame, SerialPortError, SerialReader
from magrs.hardware.protocol import Packet
from magrs.hardware.record import latency_stats
from magrs.pipeline import Tracker

from ._support import emulator, magrs_cmd, open_pty, writer

serial = pytest.importorskip("serial")


def test_track_in_process_gives_live_poses(tmp_path):
    rig = magrs.Rig.default()
    master, slave, name = open_pty()
    rd = SerialReader(name, rig=rig)
    emu = Emulator(rig, trajectory="circle", rate_hz=500, seed=3)
    truth = {}
    th = threading.Thread(
        target=emu.stream,
        args=(writer(master),),
        kwargs={"frames": 400, "on_frame": lambda f, ok: truth.__setitem__(f.seq, f.pose)},
        daemon=True,
    )
    th.start()
    csv = tmp_path / "poses.csv"
    res = track(name, rig, frames=400, reader=rd, out=csv)
    rd.close()
    th.join()
    os.close(master)
    os.close(slave)
    lines = csv.read_text().splitlines()
    assert lines[0].startswith("seq,t,x,y,z") and len(lines) == 401
    rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    est = rows[:, 2:8]
    ref = np.array([truth[int(s)] for s in rows[:, 0]])
    pe, oe = magrs.pose_errors(est, ref)
    assert np.median(pe) < 0.5 and np.median(oe) < 1.0
    assert res.frames == 400 and res.latency_us.size == 400
    assert res.counters.lost_frames == 0


def test_track_refuses_what_cannot_act_before_opening_the_port(tmp_path):
    """Bad pipeline options fail with the keyword named, before the port is touched
    (the port here does not exist: a port error would mean the check came too late)."""
    rig = magrs.Rig.default()
    nowhere = str(tmp_path / "no-such-tty")
    with pytest.raises(magrs.MagrsError, match=r"^model: unknown source model 'nope'"):
        track(nowhere, rig, model="nope", frames=1)
    with pytest.raises(magrs.MagrsError, match=r"^lut: .*missing\.npz: no such file"):
        track(nowhere, rig, lut=tmp_path / "missing.npz", frames=1)
    with pytest.raises(magrs.MagrsError, match=r"^pirnet: .*missing\.pt: no such file"):
        track(nowhere, rig, pirnet=str(tmp_path / "missing.pt"), frames=1)
    with pytest.raises(magrs.MagrsError, match=r"^tracker: .*model, lut cannot act"):
        track(nowhere, rig, tracker=Tracker(rig), model="exact", lut="x.npz", frames=1)
    with pytest.raises(magrs.MagrsError, match="made for 5 sensors, the rig has 25"):
        live_pipeline(rig, Tracker(magrs.Rig.grid(1, 5, 10.0)))
    with pytest.raises(SerialPortError, match="cannot open"):
        track(nowhere, rig, tracker=Tracker(rig), frames=1)  # a valid pipeline: now the port fails


def test_step_frame_leaves_saturated_components_out():
    """A component flagged saturated is solved around (NaN to the pipeline),
    whatever value it holds; the latency runs from the packet's arrival."""
    rig = magrs.Rig.default()
    truth = np.array([12.0, -30.0, 90.0, 0.0, 0.6, 0.8])
    b = magrs.simulate(rig, truth[None])[0]
    sat = np.zeros(b.shape, dtype=bool)
    sat[12] = True  # the sensor under the magnet reads garbage, within the range
    b_wire = b.copy()
    b_wire[12] = np.clip(b[12] + 300.0, -700.0, 700.0)
    pkt = Packet(seq=7, t_us=0, lsb_uT=1.0, counts=np.zeros((25, 3)), status=np.ones(25, np.uint8))
    frame = Frame(seq=7, t=0.5, B=b_wire, saturated=sat, t_arrival=time.perf_counter(), t_host=0.0, packet=pkt)
    tp = step_frame(Tracker(rig), frame)
    assert (tp.seq, tp.t) == (7, 0.5) and tp.converged
    pe, oe = magrs.pose_errors(tp.pose[None], truth[None])
    assert pe[0] < 1e-3 and oe[0] < 1e-2
    assert 0 < tp.latency_us < 1e6
    blind = step_frame(Tracker(rig), Frame(7, 0.5, b_wire, np.zeros(b.shape, bool), frame.t_arrival, 0.0, pkt))
    assert magrs.pose_errors(blind.pose[None], truth[None])[0][0] > 10 * pe[0]  # the garbage, used, hurts
    assert set(json.loads(tp.as_json())) == {"seq", "t", "pose", "residual_uT", "converged", "latency_us"}


def test_track_command_json_and_poses_file(tmp_path):
    out = tmp_path / "poses.h5"
    with emulator("--rate", "400", "--trajectory", "circle") as (_emu, port):
        p = subprocess.run(
            magrs_cmd("track", port, "--frames", "300", "--json", "--out", str(out)),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert p.returncode == 0, p.stderr
    objs = [json.loads(x) for x in p.stdout.splitlines()]
    assert len(objs) == 300
    assert set(objs[0]) == {"seq", "t", "pose", "residual_uT", "converged", "latency_us"}
    pose = np.array([o["pose"] for o in objs])
    assert np.allclose(np.hypot(pose[:, 0], pose[:, 1]), 82.5, atol=1.0)
    assert np.allclose(pose[:, 2], 100.0, atol=1.0)
    assert all(o["converged"] for o in objs) and np.diff([o["seq"] for o in objs]).tolist() == [1] * 299
    est = magrs.read_poses(out)
    assert np.allclose(est.pose, pose, atol=1e-5) and est.converged.all()
    assert "latency us" in p.stderr


def _circle_error(tmp_path, name, extra):
    """Mean radial + height error (mm) of ``magrs track`` (with ``extra`` options) on
    100 frames of the emulator's exact-ring circle (radius 82.5 mm at z = 100 mm)."""
    out = tmp_path / f"{name}.h5"
    with emulator("--rate", "200", "--trajectory", "circle", "--model", "exact", "--seed", "3") as (_emu, port):
        p = subprocess.run(
            magrs_cmd("track", port, "--frames", "100", "--out", str(out), *extra),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert p.returncode == 0, p.stderr
    v = magrs.read_poses(out).pose
    return np.abs(np.hypot(v[:, 0], v[:, 1]) - 82.5).mean() + np.abs(v[:, 2] - 100.0).mean()


def test_track_with_a_calibrated_model_from_diagnose(tmp_path):
    """An exact-ring rig tracked through the pseudo-terminal with the model.json
    that magrs diagnose calibrated (finite magnet size): closer to the truth
    than the dipole."""
    from magrs.diagnose import diagnose
    from magrs.physics.datasets import measured_like

    rig = magrs.Rig.default()
    m = measured_like(rig, [], seed=1, repeats=5)
    diagnose(m.recording).write(tmp_path / "diag")
    model = tmp_path / "diag" / "model.json"
    err = {
        name: _circle_error(tmp_path, name, extra)
        for name, extra in (("dipole", []), ("calibrated", ["--model", str(model)]))
    }
    assert err["calibrated"] < 0.5 * err["dipole"], err


def test_track_with_the_lookup_table(tmp_path):
    """The paper's table compensation applied live: a table built from the exact
    ring corrects the dipole estimates of the emulator's exact-ring readings."""
    from magrs.solve.lut import build_lut

    rig = magrs.Rig.default()
    lut = build_lut(lambda p: magrs.simulate(rig, p, model="exact"), rig, n_orientations=60)
    lut.background_uT = np.zeros((25, 3))
    lut.save(tmp_path / "lut.npz")
    err = {
        name: _circle_error(tmp_path, name, extra)
        for name, extra in (("dipole", []), ("lut", ["--lut", str(tmp_path / "lut.npz")]))
    }
    assert err["lut"] < 0.5 * err["dipole"], err


def _small_lut(path):
    """A coarse dipole table (quick to build), without a stored background."""
    from magrs.solve.lut import build_lut

    rig = magrs.Rig.default()
    build_lut(lambda p: magrs.simulate(rig, p), rig, step_mm=40.0, n_orientations=8).save(path)
    return path


def test_track_command_clear_errors(tmp_path):
    """Every pipeline flag acts or fails with exit 2 naming it (never silently dropped)."""

    def run(*args, env=None):
        return subprocess.run(magrs_cmd("track", "loop://", *args), capture_output=True, text=True, env=env)

    p = run("--pirnet", "c.pt", "--lut", str(tmp_path / "l.npz"))
    assert p.returncode == 2 and "--lut" in p.stderr and "l.npz" in p.stderr and "Traceback" not in p.stderr
    lut = _small_lut(tmp_path / "ok.npz")
    p = run("--pirnet", str(tmp_path / "c.pt"), "--lut", str(lut))  # the table exists: the PIRNet is read too
    assert p.returncode == 2 and "--pirnet" in p.stderr and "c.pt: no such file" in p.stderr, p.stderr
    p = run("--model", "nope")
    assert p.returncode == 2 and "--model: unknown model 'nope'" in p.stderr and "Traceback" not in p.stderr
    p = run("--model", "octupole", "--lut", str(lut))
    assert p.returncode == 2 and "--model" in p.stderr and "Traceback" not in p.stderr
    p = run("--view", "--frames", "1", env={k: v for k, v in os.environ.items() if k != "DISPLAY"})
    assert p.returncode == 2 and "--view" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(magrs_cmd("record", "/dev/no-such-tty", "--out", "x.h5"), capture_output=True, text=True)
    assert p.returncode == 2 and "cannot open" in p.stderr and "Traceback" not in p.stderr


def test_track_pirnet_with_lut_supplies_the_stored_background(tmp_path):
    """``--pirnet P --lut L``: the table corrects and the PIRNet, checked against it,
    supplies the background it stores (the table has none): a 40 uT stored background
    moves the poses (here by about 1 mm in z), so the PIRNet is not dropped."""
    pytest.importorskip("torch")
    from magrs.learn.pirnet import Normalization, PIRNet, PIRNetConfig

    rig = magrs.Rig.default()
    small = PIRNetConfig(rows=5, cols=5, features=8, blocks=1)
    bg = np.tile([0.0, 0.0, 40.0], (25, 1))
    PIRNet(small, rig, Normalization.for_rig(rig, 100.0, 5.0), background_uT=bg).save(tmp_path / "P.pt")
    lut = _small_lut(tmp_path / "L.npz")
    z = {}
    for name, extra in (
        ("lut", ["--lut", str(lut)]),
        ("both", ["--lut", str(lut), "--pirnet", str(tmp_path / "P.pt")]),
    ):
        out = tmp_path / f"{name}.h5"
        with emulator("--rate", "200", "--trajectory", "circle", "--seed", "3") as (_emu, port):
            p = subprocess.run(magrs_cmd("track", port, "--frames", "40", "--out", str(out), *extra),
                               capture_output=True, text=True, timeout=120)  # fmt: skip
        assert p.returncode == 0, p.stderr
        assert "lookup table" in p.stdout, p.stdout
        z[name] = np.nanmean(magrs.read_poses(out).pose[:, 2])
    assert abs(z["lut"] - 100.0) < 0.2 and abs(z["both"] - z["lut"]) > 0.5, z  # 1.1 mm when written


def test_sustained_200hz_tracking_loses_no_frames():
    """20 s at 200 Hz through a pseudo-terminal with tracking on: no frame lost.
    The packet-to-pose latency is printed, not asserted."""
    rig = magrs.Rig.default()
    n = 4000
    with emulator("--rate", "200", "--trajectory", "circle", "--frames", str(n + 50)) as (_emu, port):
        res = track(port, rig, frames=n)
    c = res.counters
    assert res.frames == n
    assert (c.lost_frames, c.crc_failures, c.framing_errors, c.sequence_gaps) == (0, 0, 0, 0)
    lat = latency_stats(res.latency_us)
    print(
        f"\nsustained 200 Hz x {n} frames: latency us mean {lat['mean']:.0f} p50 {lat['p50']:.0f} "
        f"p99 {lat['p99']:.0f} max {lat['max']:.0f}; lost {c.lost_frames}"
    )
