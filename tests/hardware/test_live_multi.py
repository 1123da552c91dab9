"""Several magnets on the live path: the emulator's K-magnet frames and in-process tracking over a real
pseudo-terminal (magrs.hardware.emulator, magrs.hardware.live with ``n_magnets``)."""

import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

import magrs
from magrs.hardware.emulator import Emulator, trajectory_poses
from magrs.hardware.live import TrackedPose, track
from magrs.hardware.port import SerialReader
from magrs.hardware.protocol import decode_packet
from magrs.solve.multi import best_permutation, identity_swaps

from ._support import emulator, magrs_cmd, open_pty, writer

serial = pytest.importorskip("serial")
RIG = magrs.Rig.default()


def _counts(data: bytes) -> np.ndarray:
    return decode_packet(data[:-1]).counts


def dipole_field_numpy(sensors: np.ndarray, centre: np.ndarray, axis: np.ndarray, k: float) -> np.ndarray:
    """The point dipole written out (the paper's eq. 4-6; shares no code with magrs), uT."""
    d = sensors - centre
    r = np.linalg.norm(d, axis=1)[:, None]
    return k * (3.0 * (d @ axis)[:, None] * d / r**5 - axis / r**3)


def test_emulated_frame_of_two_magnets_is_the_sum_of_their_point_dipoles():
    """The wire counts of a noise-free K = 2 frame against an independent oracle: two point dipoles
    (NumPy formula, not the core) summed, at the poses the emulator reports as its truth."""
    emu = Emulator(RIG, trajectory="circle", magnets=2, noise_uT=0.0, seed=1)
    m = RIG.magnet.strength_uT_mm3
    for f, data in emu.packets(40)[::13]:
        assert f.pose.shape == (2, 6)
        want = sum(dipole_field_numpy(RIG.sensor_positions, f.pose[j, :3], f.pose[j, 3:], m) for j in range(2))
        want = np.clip(want, -RIG.sensor.range_uT, RIG.sensor.range_uT)
        got = _counts(data) * emu.lsb_uT
        assert np.abs(got - want).max() <= 0.51 * emu.lsb_uT + 1e-9  # quantisation only
        one = dipole_field_numpy(RIG.sensor_positions, f.pose[0, :3], f.pose[0, 3:], m)
        assert np.abs(got - np.clip(one, -RIG.sensor.range_uT, RIG.sensor.range_uT)).max() > 5.0  # both count


def test_emulator_paths_of_k_magnets():
    """Circle: phases 2 pi j / K apart at the workspace's K height slices; static: 60 mm apart;
    random walk: one walk per magnet, inside the workspace; K = 1 keeps its (6,) pose."""
    lo, hi = RIG.workspace.as_array()
    f = [fr for fr, _ in Emulator(RIG, magnets=3, rate_hz=100, seed=0).packets(30)]
    p = np.array([x.pose for x in f])
    assert p.shape == (30, 3, 6)
    assert np.allclose(p, trajectory_poses(RIG, "circle", np.arange(30) / 100.0, 3))
    assert np.allclose(np.hypot(p[..., 0], p[..., 1]), 82.5) and np.allclose(p[0, :, 2], lo[2] + (hi[2] - lo[2]) *
                                                                               (np.arange(3) + 0.5) / 3)  # fmt: skip
    phase = np.angle(p[0, :, 0] + 1j * p[0, :, 1])
    assert np.allclose(np.mod(np.diff(phase), 2 * np.pi), 2 * np.pi / 3)
    s = Emulator(RIG, trajectory="static", magnets=2).packets(2)[1][0].pose
    assert np.allclose(s[:, :3], [[-30, 0, 100], [30, 0, 100]])
    w = np.array([x.pose for x, _ in Emulator(RIG, trajectory="random-walk", magnets=2, seed=2).packets(400)])
    assert np.all((w[..., :3] >= lo - 1e-9) & (w[..., :3] <= hi + 1e-9))
    assert np.linalg.norm(w[-1, 0, :3] - w[-1, 1, :3]) > 1.0 and np.allclose(np.linalg.norm(w[..., 3:], axis=-1), 1)
    assert Emulator(RIG).packets(1)[0][0].pose.shape == (6,)


def test_emulator_refuses_a_magnet_count_the_rig_cannot_give():
    three = magrs.Rig(RIG.sensor_positions, magnets=[magrs.Magnet()] * 3)
    with pytest.raises(magrs.MagrsError, match=r"^magnets: 2 asked, the rig lists 3 magnets"):
        Emulator(three, magnets=2)
    with pytest.raises(magrs.MagrsError, match=r"^magnets: 1 asked, the rig lists 3 magnets"):
        Emulator(three, magnets=1)
    with pytest.raises(magrs.MagrsError, match=r"^magnets: "):
        Emulator(RIG, magnets=0)
    assert Emulator(three).n_magnets == 3  # default: the rig's count


def test_track_two_magnets_in_process_keeps_identities(tmp_path):
    """An emulator thread writes K = 2 frames into a real pseudo-terminal; track(n_magnets=2) reads
    them: every frame's two poses near the truth, in one order from the first frame on, CSV per magnet."""
    master, slave, name = open_pty()
    rd = SerialReader(name, rig=RIG)
    emu = Emulator(RIG, trajectory="circle", magnets=2, rate_hz=400, seed=3, period_s=2.0)
    truth: dict[int, np.ndarray] = {}
    keep = lambda f, _ok: truth.__setitem__(f.seq, f.pose)  # noqa: E731
    th = threading.Thread(target=emu.stream, args=(writer(master),), kwargs={"frames": 300, "on_frame": keep},
                          daemon=True)  # fmt: skip
    th.start()
    csv = tmp_path / "poses.csv"
    seen: list[TrackedPose] = []
    res = track(name, RIG, n_magnets=2, frames=300, reader=rd, out=csv, on_pose=lambda tp, _f: seen.append(tp))
    rd.close()
    th.join()
    os.close(master)
    os.close(slave)
    assert res.frames == 300 and res.counters.lost_frames == 0
    lines = csv.read_text().splitlines()
    assert lines[0] == "seq,t," + ",".join(f"{c}{j}" for j in range(2) for c in ("x", "y", "z", "mx", "my", "mz")) + (
        ",residual_uT,converged,latency_us")  # fmt: skip
    rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    est = rows[:, 2:14].reshape(-1, 2, 6)
    ref = np.array([truth[int(s)] for s in rows[:, 0]])
    perm, _ = best_permutation(est[0], ref[0])
    ref = ref[:, list(perm)]  # identical magnets: the first (cold) frame fixes the labels
    assert identity_swaps(est, ref) == 0
    err = np.linalg.norm(est[..., :3] - ref[..., :3], axis=-1)
    assert np.median(err) < 0.5 and err.max() < 3.0
    assert np.allclose(np.array([tp.pose for tp in seen]), est, atol=1e-5)
    assert all(tp.covariance.shape == (2, 6, 6) and tp.covariance_joint.shape == (12, 12) for tp in seen)
    assert np.mean([tp.fit_ok for tp in seen]) > 0.9


def test_tracked_pose_json_of_k_magnets():
    tp = TrackedPose(seq=4, t=0.02, pose=np.array([[1.0, 2, 3, 0, 0, 1], [np.nan] * 6]), residual_uT=0.3,
                     converged=True, latency_us=120.0)  # fmt: skip
    obj = json.loads(tp.as_json())
    assert obj["pose"] == [[1.0, 2.0, 3.0, 0.0, 0.0, 1.0], [None] * 6]
    assert set(obj) == {"seq", "t", "pose", "residual_uT", "converged", "latency_us"}
    assert json.loads(TrackedPose(4, 0.0, np.arange(6.0), 0.3, True, 1.0).as_json())["pose"] == list(range(6))


def _truth_by_seq(seqs: np.ndarray, rate_hz: float) -> np.ndarray:
    """The truth of ``magrs emulate --magnets 2`` (circle, seq_start 0, no seq jumps): frame seq at seq / rate."""
    return trajectory_poses(RIG, "circle", np.asarray(seqs, dtype=np.float64) / rate_hz, 2)


def test_emulate_then_track_two_magnets_over_a_pty(tmp_path):
    """``magrs emulate --magnets 2`` (its own process, a real pseudo-terminal) -> ``magrs track --magnets 2
    --json --out``: the poses against the emulator's truth (identities kept from the first frame) and the
    poses file (FORMAT section 4: (T, K, 6), (T, K, 6, 6), (T, 6K, 6K)) holding what was printed."""
    out = tmp_path / "poses.h5"
    with emulator("--magnets", "2", "--rate", "200", "--frames", "500") as (_emu, port):
        p = subprocess.run(magrs_cmd("track", port, "--magnets", "2", "--frames", "400", "--json", "--out", str(out)),
                           capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    objs = [json.loads(x) for x in p.stdout.splitlines()]
    assert len(objs) == 400 and "2 magnets" in p.stderr and "latency us" in p.stderr
    seq = np.array([o["seq"] for o in objs])
    assert np.diff(seq).tolist() == [1] * 399
    est = np.array([o["pose"] for o in objs], dtype=np.float64)
    ref = _truth_by_seq(seq, 200.0)
    perm, _ = best_permutation(est[0], ref[0])
    ref = ref[:, list(perm)]
    assert identity_swaps(est, ref) == 0
    err = np.linalg.norm(est[..., :3] - ref[..., :3], axis=-1)
    assert np.median(err) < 0.5 and err.max() < 3.0, (np.median(err), err.max())
    f = magrs.read_poses(out)
    assert f.pose.shape == (400, 2, 6) and f.n_magnets == 2
    assert np.allclose(f.pose, est, atol=1e-5) and f.converged.all() and f.fit_ok.mean() > 0.9
    assert f.covariance.shape == (400, 2, 6, 6) and f.covariance_joint.shape == (400, 12, 12)
    for j in range(2):  # each magnet's block is its block of the joint bound
        assert np.allclose(f.covariance[:, j], f.covariance_joint[:, 6 * j : 6 * j + 6, 6 * j : 6 * j + 6])
    std = np.sqrt(np.trace(f.covariance[:, :, :3, :3], axis1=2, axis2=3))
    assert 0.3 < np.median(err) / np.median(std) < 3.0  # the bound describes the error it reports
    assert "x2 magnets" in f.model


def _tracker_until(port: str, out, n_lines: int) -> tuple[subprocess.Popen, list[str]]:
    """``magrs track --magnets 2 --json --out`` on ``port``, until it has printed ``n_lines`` poses
    (its stderr goes to ``out`` + ``.err``, read back by :func:`_rest`)."""
    err = open(f"{out}.err", "w")  # a file: a full stderr pipe can never block the tracker
    tr = subprocess.Popen(magrs_cmd("track", port, "--magnets", "2", "--json", "--out", str(out)),
                          stdout=subprocess.PIPE, stderr=err, text=True)  # fmt: skip
    err.close()
    assert tr.stdout is not None
    lines = [tr.stdout.readline() for _ in range(n_lines)]
    assert all(ln.startswith("{") for ln in lines), (lines[-1], tr.poll())
    return tr, lines


def _rest(tr: subprocess.Popen, out, timeout_s: float = 30.0) -> tuple[str, str]:
    """The tracker's remaining stdout (what ``readline`` buffered included: ``communicate`` reads the
    pipe itself and would lose it) and its stderr, once it has exited."""
    box: dict[str, str] = {}
    assert tr.stdout is not None
    reader = threading.Thread(target=lambda: box.update(out=tr.stdout.read()))  # type: ignore[union-attr]
    reader.start()
    tr.wait(timeout=timeout_s)
    reader.join(timeout=timeout_s)
    tr.stdout.close()
    return box["out"], open(f"{out}.err").read()


def test_track_two_magnets_ctrl_c_keeps_a_valid_poses_file(tmp_path):
    out = tmp_path / "poses.h5"
    with emulator("--magnets", "2", "--rate", "200") as (_emu, port):
        tr, lines = _tracker_until(port, out, 100)
        tr.send_signal(signal.SIGINT)
        rest, err = _rest(tr, out)
    assert tr.returncode == 130, err
    printed = [json.loads(x) for x in lines + rest.splitlines()]
    f = magrs.read_poses(out)
    assert f.pose.shape == (len(printed), 2, 6) and len(printed) >= 100
    assert np.allclose(f.pose, np.array([o["pose"] for o in printed], dtype=np.float64), atol=1e-5)
    assert f.covariance_joint.shape == (len(printed), 12, 12)


def test_track_two_magnets_port_death_keeps_a_valid_poses_file(tmp_path):
    out = tmp_path / "poses.h5"
    with emulator("--magnets", "2", "--rate", "200") as (emu, port):
        tr, lines = _tracker_until(port, out, 100)
        emu.kill()  # the device vanishes mid-stream
        rest, err = _rest(tr, out)
    assert tr.returncode == 3, err
    assert "lost" in err
    printed = [json.loads(x) for x in lines + rest.splitlines()]
    f = magrs.read_poses(out)
    assert f.pose.shape == (len(printed), 2, 6) and len(printed) >= 100
    assert np.allclose(f.pose, np.array([o["pose"] for o in printed], dtype=np.float64), atol=1e-5)
    ref = _truth_by_seq(np.array([o["seq"] for o in printed]), 200.0)
    perm, _ = best_permutation(f.pose[0], ref[0])
    assert np.median(np.linalg.norm(f.pose[..., :3] - ref[:, list(perm), :3], axis=-1)) < 0.5


def test_track_two_magnets_sigkilled_leaves_a_readable_poses_file(tmp_path):
    """``magrs track --magnets 2 --out x.h5`` killed by SIGKILL at a random moment, 3 times: each file
    reads back (rows a torn write left incomplete dropped with a warning), holding poses near the truth."""
    import random
    import warnings

    rng = random.Random(7)
    with emulator("--magnets", "2", "--rate", "400") as (_emu, port):
        for i in range(3):
            out = tmp_path / f"killed-{i}.h5"
            tr, _lines = _tracker_until(port, out, 50)
            time.sleep(rng.uniform(0.1, 1.0))
            tr.send_signal(signal.SIGKILL)
            _rest(tr, out)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", magrs.io.RecoveryWarning)
                f = magrs.read_poses(out)
            assert f.pose.shape[1:] == (2, 6) and f.pose.shape[0] >= 1
            assert f.covariance_joint.shape == (f.pose.shape[0], 12, 12)
            ok = np.isfinite(f.pose).all(axis=(1, 2))
            assert ok.mean() > 0.9 and np.all(np.abs(np.hypot(f.pose[ok, :, 0], f.pose[ok, :, 1]) - 82.5) < 3.0)


def test_live_status_line_and_pipeline_options_of_k_magnets():
    """The one-line status names each magnet's centre; a built Tracker fixes K (n_magnets refused beside it)."""
    import io

    from magrs.hardware.live import _Display, live_pipeline
    from magrs.hardware.protocol import Counters
    from magrs.pipeline import Tracker

    out = io.StringIO()
    tp = TrackedPose(1, 0.0, np.array([[10.0, -20.0, 80.0, 0, 0, 1], [-30.0, 40.0, 120.0, 0, 0, 1]]), 0.31, True, 500.0)
    _Display(out).update(1, tp, Counters(), force=True)
    line = out.getvalue()
    assert "0:   10.0  -20.0   80.0" in line and "1:  -30.0   40.0  120.0" in line and "res  0.310 uT" in line
    with pytest.raises(magrs.MagrsError, match=r"^tracker: .*n_magnets cannot act with it"):
        live_pipeline(RIG, Tracker(RIG), n_magnets=2)
    assert live_pipeline(RIG, n_magnets=3).n_magnets == 3


def test_a_rig_of_two_different_magnets_is_emulated_and_tracked_in_its_order(tmp_path):
    """A rig TOML of two magnets ([[magnets]], 1.35 T and 1.0 T): emulate and track take K from it; the
    magnets differ, so even the first (cold) frame labels them in the rig's order: no permutation."""
    rig = magrs.Rig(RIG.sensor_positions, magnets=[magrs.Magnet(), magrs.Magnet(remanence_T=1.0)])
    path = tmp_path / "two.toml"
    rig.save(path)
    with emulator("--rig", str(path), "--rate", "200", "--frames", "300") as (_emu, port):
        p = subprocess.run(magrs_cmd("track", port, "--rig", str(path), "--frames", "150", "--json"),
                           capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    objs = [json.loads(x) for x in p.stdout.splitlines()]
    est = np.array([o["pose"] for o in objs], dtype=np.float64)
    ref = trajectory_poses(rig, "circle", np.array([o["seq"] for o in objs]) / 200.0, 2)
    assert est.shape == (150, 2, 6)
    err = np.linalg.norm(est[..., :3] - ref[..., :3], axis=-1)  # no permutation
    assert np.median(err) < 0.5 and err.max() < 3.0
