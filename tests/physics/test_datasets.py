import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

import magrs
from magrs.physics import datasets as ds
from magrs.physics import effects as fx


def run(*args):
    exe = shutil.which("magrs")
    cmd = [exe, *args] if exe else [sys.executable, "-m", "magrs.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_paper_simulated_set_grid(rig):
    poses = ds.paper_grid(rig)
    assert poses.shape == (58320, 6)
    assert sorted(np.unique(poses[:, 0])) == list(np.arange(-80, 81, 20.0))
    assert sorted(np.unique(poses[:, 2])) == [60.0, 80.0, 100.0, 120.0, 140.0]
    np.testing.assert_allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0)
    # 144 distinct orientations covering the sphere, the same at every position
    ori = poses[:144, 3:]
    assert len(np.unique(np.round(ori, 9), axis=0)) == 144
    assert abs(ori.mean(axis=0)).max() < 0.02
    np.testing.assert_array_equal(poses[144:288, 3:], ori)


def test_simulated_set_written_as_a_recording(tmp_path, rig):
    poses, b = ds.paper_simulated_set(rig, seed=1)
    clean = magrs.simulate(rig, poses[:100])
    assert 0.25 < np.std(b[:100] - clean) < 0.35
    path = tmp_path / "sim.h5"
    ds.write_simulated_set(path, rig, poses, b)
    rec = magrs.read_recording(path)
    assert rec.n_frames == 58320 and rec.source == "simulated"
    np.testing.assert_array_equal(rec.pose, poses)
    np.testing.assert_array_equal(rec.B[-5:], b[-5:])


def test_measured_like_recording_conceals_its_effects(tmp_path, rig):
    effects = fx.random_effects(rig, 2, n_effects=3)
    m = ds.measured_like(rig, effects, seed=2)
    rec = m.recording
    assert rec.n_frames == 14400 and rec.source == "measured"
    assert len(np.unique(rec.config)) == 288
    assert np.all(np.bincount(rec.config) == 50)
    # repeats of a configuration share the reference pose, and differ by noise only
    same = rec.config == rec.config[0]
    assert np.all(rec.pose[same] == rec.pose[0])
    assert 0.2 < np.nanstd(rec.B[same][:, 12] - rec.B[same][:, 12].mean(axis=0)) < 0.5
    # quantised to the LSB, clipped at the range
    counts = rec.B / rig.sensor.lsb_uT
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.abs(rec.B).max() <= rig.sensor.range_uT
    assert rec.background.shape == (100, 25, 3)
    assert m.test.n_frames == 147 * 5
    # the file says nothing about the effects; the truth does
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, rec)
    with h5py.File(path) as f:
        text = json.dumps({k: str(v) for k, v in f.attrs.items()})
    for e in effects:
        assert e.name not in text and e.name not in rec.description
    assert [e["name"] for e in m.truth["effects"]] == [e.name for e in effects]
    # the exact magnet (finite size) is always in the source
    plain = ds.measured_like(rig, [], seed=2, n_configs=288, repeats=1)
    d = plain.recording.B - magrs.simulate(rig, plain.recording.pose)
    assert np.nanmax(np.abs(d)) > 5.0


def test_trajectories(rig):
    c = ds.circle_trajectory(400)
    np.testing.assert_allclose(np.linalg.norm(c[:, :2], axis=1), 82.5)
    np.testing.assert_allclose(np.einsum("ij,ij->i", c[:, :2], c[:, 3:5]), 0.0, atol=1e-9)  # tangent axis
    w = ds.random_walk(rig, 2000, 100.0, seed=3)
    lo, hi = rig.workspace.as_array()
    assert np.all(w[:, :3] >= lo - 1e-9) and np.all(w[:, :3] <= hi + 1e-9)
    step = np.linalg.norm(np.diff(w[:, :3], axis=0), axis=1)
    assert step.max() < 1.0  # 40 mm/s at 100 Hz
    rec = ds.dynamic_recording(rig, c, 200.0, [fx.TimeLag(0.01)])
    np.testing.assert_allclose(np.diff(rec.t), 1 / 200.0)


def test_simulate_command_with_concealed_effects(tmp_path):
    rec, test, truth = tmp_path / "rec.h5", tmp_path / "test.h5", tmp_path / "truth.json"
    p = run(
        "simulate",
        "measured",
        "--out",
        str(rec),
        "--test-out",
        str(test),
        "--conceal-random",
        "7",
        "--truth",
        str(truth),
        "--configs",
        "48",
        "--repeats",
        "4",
        "--test-poses",
        "20",
    )
    assert p.returncode == 0, p.stderr
    assert "effects:" not in p.stdout  # concealed
    r = magrs.read_recording(rec)
    assert r.n_frames == 48 * 4 and magrs.read_recording(test).n_frames == 100
    t = ds.read_truth(truth)
    assert t["seed"] == 7 and len(t["effects"]) >= 1
    assert [e["name"] for e in t["effects"]] == [e.name for e in fx.random_effects(magrs.Rig.default(), 7)]
    p = run(
        "simulate",
        "trajectory",
        "--kind",
        "random-walk",
        "--rate",
        "200",
        "--seconds",
        "1",
        "--out",
        str(tmp_path / "dyn.h5"),
        "--effects",
        "background_field,offset_drift",
    )
    assert p.returncode == 0, p.stderr
    assert magrs.read_recording(tmp_path / "dyn.h5").n_frames == 200
    p = run("simulate", "measured", "--out", str(rec), "--effects", "warp_drive")
    assert p.returncode == 2 and "unknown name 'warp_drive'" in p.stderr


def test_import_csv_round_trip_and_errors(tmp_path, rig):
    poses = ds.test_poses(rig, 12)
    b = magrs.simulate(rig, poses, noise=True, seed=4)
    b[3, 5, 1] = np.nan
    header = (
        ["t"]
        + [f"b{i}_{a}" for i in range(25) for a in "xyz"]
        + ["pose_x", "pose_y", "pose_z", "pose_mx", "pose_my", "pose_mz", "config"]
    )
    lines = [",".join(header)]
    for k in range(12):
        vals = [f"{k * 0.01:.6f}"] + ["" if np.isnan(v) else repr(float(v) / 100.0) for v in b[k].ravel()]
        vals += [repr(float(v)) for v in poses[k]] + [str(k // 3)]
        lines.append(",".join(vals))
    csv_path = tmp_path / "log.csv"
    csv_path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "imp.h5"
    p = run("import-csv", str(csv_path), "--out", str(out), "--units", "G")
    assert p.returncode == 0, p.stderr
    rec = magrs.read_recording(out)
    np.testing.assert_allclose(rec.B, b, rtol=1e-12)
    assert np.isnan(rec.B[3, 5, 1])
    np.testing.assert_allclose(rec.pose, poses, rtol=1e-12)
    np.testing.assert_array_equal(rec.config, np.arange(12) // 3)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,b0_x\n0,1\n")
    with pytest.raises(magrs.MagrsError, match="missing column"):
        ds.import_csv(bad, rig)
    lines[3] = lines[3].replace(lines[3].split(",")[4], "abc", 1)
    bad.write_text("\n".join(lines))
    with pytest.raises(magrs.MagrsError, match="line 4, column 'b1_x': 'abc' is not a number"):
        ds.import_csv(bad, rig)
