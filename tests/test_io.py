import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

import magrs
from conftest import random_poses


def make_recording(rig, n=30, seed=0, with_pose=True):
    poses = random_poses(n, seed, rig)
    b = magrs.simulate(rig, poses, noise=True, seed=seed)
    b[3, 7] = np.nan
    return magrs.Recording(
        rig=rig,
        t=np.arange(n) / 100.0,
        B=b,
        pose=poses if with_pose else None,
        config=np.repeat(np.arange(n // 5), 5),
        background=np.random.default_rng(1).normal(size=(4, rig.n_sensors, 3)),
        source="measured",
        description="test",
    )


def test_recording_round_trip(tmp_path, rig):
    rec = make_recording(rig)
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, rec)
    back = magrs.read_recording(path)
    np.testing.assert_array_equal(back.B, rec.B)  # NaN positions too
    np.testing.assert_array_equal(back.t, rec.t)
    np.testing.assert_array_equal(back.pose, rec.pose)
    np.testing.assert_array_equal(back.config, rec.config)
    np.testing.assert_array_equal(back.background, rec.background)
    assert back.rig == rig
    assert back.source == "measured" and back.description == "test"
    with h5py.File(path) as f:  # the v1 layout, exactly
        assert f.attrs["format"] == "magrs-recording" and f.attrs["version"] == 1
        assert f["array/positions"].shape == (25, 3)
        assert f["array"].attrs["sensor_model"] == "QMC5883L"
        assert f["array"].attrs["range_uT"] == 800.0
        assert f["magnet"].attrs["shape"] == "ring"
        assert f["magnet"].attrs["inner_radius_mm"] == 5.0
        assert f["frames/B"].dtype == np.float64 and f["frames/B"].shape == (30, 25, 3)
        assert f["frames/config"].dtype == np.int64
        assert f["frames/B"].compression == "gzip"


def test_a_file_written_without_magrs_is_read(tmp_path):
    """Another lab's script writes only the v1 minimum with h5py."""
    path = tmp_path / "foreign.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "magrs-recording"
        f.attrs["version"] = 1
        f.attrs["source"] = "measured"
        a = f.create_group("array")
        a.create_dataset("positions", data=np.array([[0, 0, 0], [30, 0, 0], [0, 30, 0.0]]))
        a.attrs["sensor_model"] = "MLX90393"
        a.attrs["range_uT"] = 5000.0
        a.attrs["lsb_uT"] = 0.15
        m = f.create_group("magnet")
        m.attrs["shape"] = "cylinder"
        for k, v in [("inner_radius_mm", 0.0), ("outer_radius_mm", 3.0), ("length_mm", 6.0), ("remanence_T", 1.2)]:
            m.attrs[k] = v
        f.create_dataset("frames/t", data=np.arange(4.0))
        f.create_dataset("frames/B", data=np.ones((4, 3, 3)))
    rec = magrs.read_recording(path)
    assert rec.rig.n_sensors == 3 and rec.rig.sensor.name == "MLX90393"
    assert rec.rig.magnet.shape == "cylinder" and rec.pose is None and rec.config is None


def _corrupt(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda f: f.attrs.__setitem__("version", 3), "unsupported version 3"),
        (lambda f: f.attrs.__setitem__("version", 1.7), "expected an integer"),
        (lambda f: f.attrs.__setitem__("format", "something"), "'format' is 'something'"),
        (lambda f: f.attrs.__delitem__("format"), "missing root attribute 'format'"),
        (lambda f: f.attrs.__setitem__("source", "guessed"), "'source'"),
        (lambda f: f.__delitem__("frames/t"), "missing dataset /frames/t"),
        (lambda f: f.__delitem__("array/positions"), "missing dataset /array/positions"),
        (lambda f: f["array"].attrs.__delitem__("range_uT"), "range_uT"),
        (lambda f: f["magnet"].attrs.__setitem__("shape", "cube"), "'shape' is 'cube'"),
        (lambda f: f["array/positions"].__setitem__((2, 0), np.nan), "non-finite position \\(sensor 2\\)"),
        (
            lambda f: (f.__delitem__("frames/t"), f.create_dataset("frames/t", data=np.zeros(7))),
            "frames/t has shape \\(7,\\)",
        ),
        (
            lambda f: (f.__delitem__("frames/pose"), f.create_dataset("frames/pose", data=np.zeros((30, 5)))),
            "frames/pose has shape",
        ),
        (
            lambda f: (f.__delitem__("frames/B"), f.create_dataset("frames/B", data=np.zeros((30, 24, 3)))),
            "expected \\(T, 25, 3\\)",
        ),
        (
            lambda f: (
                f.__delitem__("frames/config"),
                f.create_dataset("frames/config", data=np.zeros(3, dtype=np.int64)),
            ),
            "frames/config",
        ),
    ],
)
def test_malformed_recordings_are_refused_with_a_clear_message(tmp_path, rig, mutate, match):
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, make_recording(rig))
    _corrupt(path, mutate)
    with pytest.raises(magrs.FormatError, match=match) as info:
        magrs.read_recording(path)
    assert isinstance(info.value, ValueError)


def test_not_a_file_or_not_hdf5(tmp_path):
    with pytest.raises(magrs.FormatError, match="no such file"):
        magrs.read_recording(tmp_path / "nope.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(magrs.FormatError, match="not a readable HDF5"):
        magrs.read_recording(junk)


def test_writer_appends_and_an_interrupted_writer_leaves_a_valid_file(tmp_path):
    path = tmp_path / "live.h5"
    script = textwrap.dedent(
        f"""
        import os, numpy as np, magrs
        rig = magrs.Rig.default()
        w = magrs.RecordingWriter({str(path)!r}, rig, source="measured", with_pose=True)
        for i in range(37):
            w.append(i / 200.0, np.full((25, 3), float(i)))
        os._exit(0)  # killed: no close(), no atexit
        """
    )
    subprocess.run([sys.executable, "-c", script], check=True)
    rec = magrs.read_recording(path)
    assert rec.n_frames == 37
    np.testing.assert_array_equal(rec.B[:, 0, 0], np.arange(37.0))
    assert np.all(np.isnan(rec.pose))


def test_writer_validates_appends(tmp_path, rig):
    with magrs.RecordingWriter(tmp_path / "w.h5", rig) as w:
        with pytest.raises(magrs.FormatError, match="B: expected shape"):
            w.append([0.0, 1.0], np.zeros((2, 24, 3)))
        with pytest.raises(magrs.FormatError, match="pose"):
            w.append(0.0, np.zeros((25, 3)), pose=np.zeros(6))
        w.append(np.arange(3.0), np.zeros((3, 25, 3)))
    assert magrs.read_recording(tmp_path / "w.h5").n_frames == 3


def test_poses_round_trip_and_validation(tmp_path):
    t = 11
    pose = np.random.default_rng(0).normal(size=(t, 6))
    pose[4] = np.nan
    cov = np.tile(np.eye(6), (t, 1, 1))
    path = tmp_path / "poses.h5"
    magrs.write_poses(path, pose, np.ones(t), np.arange(t) % 2 == 0, covariance=cov, model="dipole")
    back = magrs.read_poses(path)
    np.testing.assert_array_equal(back.pose, pose)
    np.testing.assert_array_equal(back.converged, np.arange(t) % 2 == 0)
    np.testing.assert_array_equal(back.covariance, cov)
    assert back.model == "dipole"
    with h5py.File(path) as f:
        assert f.attrs["format"] == "magrs-poses" and f.attrs["version"] == 1
        assert f["estimates/converged"].dtype == np.bool_
    with pytest.raises(magrs.FormatError, match="residual_uT"):
        magrs.write_poses(path, pose, np.ones(t - 1), np.ones(t, bool))
    _corrupt(path, lambda f: f.__delitem__("estimates/converged"))
    with pytest.raises(magrs.FormatError, match="/estimates/converged"):
        magrs.read_poses(path)


def test_poses_optional_items_round_trip_and_validation(tmp_path):
    """FORMAT section 4's optional items: strength, background_uT, present, fit_ok (absent -> None)."""
    t = 7
    rng = np.random.default_rng(1)
    pose = rng.normal(size=(t, 6))
    present = np.array([True, True, False, True, False, True, True])
    pose[~present] = np.nan
    fit_ok = np.array([True, False, True, True, True, False, True])
    strength, bg = rng.uniform(0.9, 1.1, t), rng.normal(size=(t, 3)) * 40.0
    path = tmp_path / "p.h5"
    kw = dict(strength=strength, background_uT=bg, present=present, fit_ok=fit_ok)
    magrs.write_poses(path, pose, np.ones(t), np.ones(t, bool), **kw)
    back = magrs.read_poses(path)
    np.testing.assert_array_equal(back.strength, strength)
    np.testing.assert_array_equal(back.background_uT, bg)
    assert back.present.dtype == np.bool_ and back.present.tolist() == present.tolist()
    assert back.fit_ok.tolist() == fit_ok.tolist()
    with h5py.File(path) as f:
        assert f["estimates/present"].dtype == np.bool_ and f["estimates/background_uT"].shape == (t, 3)
    magrs.write_poses(path, pose, np.ones(t), np.ones(t, bool))
    old = magrs.read_poses(path)
    assert old.strength is None and old.background_uT is None and old.present is None and old.fit_ok is None
    with pytest.raises(magrs.FormatError, match=r"background_uT: has shape \(7,\), expected \(7, 3\)"):
        magrs.write_poses(path, pose, np.ones(t), np.ones(t, bool), background_uT=np.ones(t))
    with pytest.raises(magrs.FormatError, match="present: expected booleans"):
        magrs.write_poses(path, pose, np.ones(t), np.ones(t, bool), present=np.full(t, 0.5))
    with pytest.raises(magrs.FormatError, match="present: frame 2 is absent"):
        magrs.write_poses(path, np.nan_to_num(pose), np.ones(t), np.ones(t, bool), present=present)
    magrs.write_poses(path, pose, np.ones(t), np.ones(t, bool), **kw)
    _corrupt(path, lambda f: f["estimates/pose"].write_direct(np.nan_to_num(pose)))
    with pytest.raises(magrs.FormatError, match="/estimates/present: frame 2 is absent"):
        magrs.read_poses(path)
    magrs.write_poses(path, pose, np.ones(t), np.ones(t, bool), **kw)
    with h5py.File(path, "a") as f:
        del f["estimates/strength"]
        f["estimates/strength"] = np.ones((t, 2))
    with pytest.raises(magrs.FormatError, match="/estimates/strength: has shape"):
        magrs.read_poses(path)


# ------------------------------------------------ issue 13: hostile and damaged files
def _swap(name, data):
    def mutate(f):
        if name in f:
            del f[name]
        f[name] = data

    return mutate


def _group(name):
    def mutate(f):
        del f[name]
        f.create_group(name)

    return mutate


def _set_attr(node, key, value):
    return lambda f: f[node].attrs.__setitem__(key, value)


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (_swap("frames/B", np.array([b"abc"] * 30)), "/frames/B has dtype \\|S3, expected real numbers"),
        (_swap("frames/B", np.zeros(30, dtype=[("a", "f8"), ("b", "f8")])), "/frames/B has dtype"),
        (_group("frames/B"), "/frames/B is a group, expected a dataset"),
        (_swap("frames/B", np.zeros((30, 25, 3), complex)), "/frames/B has dtype complex128"),
        (_swap("frames/config", np.array([b"a"] * 30)), "/frames/config has dtype"),
        (_swap("frames/config", np.full(30, 0.5)), "/frames/config must hold integers"),
        (_swap("background/B", np.full((2, 25, 3), np.inf)), "/background/B holds infinite readings"),
        (_swap("frames/orientation", np.array([b"q"] * 30)), "/frames/orientation has dtype"),
        (_set_attr("array", "noise_uT", "abc"), "'noise_uT' is malformed"),
        (_set_attr("array", "noise_uT", np.ones(4)), "'noise_uT' is malformed"),
        (_set_attr("array", "noise_uT", -1.0), "noise_uT"),
        (_set_attr("magnet", "moment_Am2", "abc"), "'moment_Am2' is malformed"),
        (_set_attr("magnet", "moment_Am2", np.ones(3)), "'moment_Am2' is malformed"),
        (_set_attr("workspace", "min_mm", 3.0), "/workspace attrs min_mm and max_mm must be 3 numbers"),
        (_set_attr("workspace", "max_mm", "far"), "/workspace attrs min_mm and max_mm must be 3 numbers"),
        (_set_attr("array", "grid_shape", 5), "'grid_shape' must be two integers"),
        (_set_attr("array", "grid_shape", [25]), "'grid_shape' must be two integers"),
        (_set_attr("magnet", "shape", np.bytes_(b"\xff\xfe")), "'shape' is malformed"),
        (lambda f: f.attrs.__setitem__("version", "1"), "'version' is '1', expected an integer"),
        (lambda f: f.attrs.__setitem__("version", 1.7), "expected an integer"),
        (_group("array/positions"), "/array/positions is a group"),
    ],
)
def test_hostile_recordings_are_refused_naming_the_item(tmp_path, rig, mutate, match):
    path = tmp_path / "rec.h5"
    rec = make_recording(rig)
    rec.orientation = None
    magrs.write_recording(path, rec)
    _corrupt(path, mutate)
    with pytest.raises(magrs.FormatError, match=match):
        magrs.read_recording(path)


def test_a_small_file_declaring_20_million_frames_is_refused_before_allocating(tmp_path, rig):
    path = tmp_path / "forged.h5"
    magrs.write_recording(path, make_recording(rig, with_pose=False))

    def forge(f):
        for name, tail in (("frames/t", ()), ("frames/B", (25, 3)), ("frames/config", ())):
            del f[name]
            f.create_dataset(name, shape=(20_000_000, *tail), dtype="f8", chunks=(1000, *tail), compression="gzip")
        f["frames/t"][:10] = np.arange(10.0)

    _corrupt(path, forge)
    assert path.stat().st_size < 100_000
    with pytest.raises(magrs.FormatError, match="declares 20000000 frames but the file holds data for 0 only"):
        magrs.read_recording(path)


def test_memory_is_checked_before_reading(tmp_path, rig, monkeypatch):
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, make_recording(rig))
    monkeypatch.setenv("MAGRS_MAX_BYTES", "1000")
    with pytest.raises(magrs.errors.ResourceError, match="/frames \\(30 frames\\): needs") as info:
        magrs.read_recording(path)
    assert isinstance(info.value, MemoryError) and isinstance(info.value, magrs.MagrsError)


def _damage_last_chunk(path, name):
    with h5py.File(path, "r") as f:
        d = f[name]
        info = d.id.get_chunk_info(d.id.get_num_chunks() - 1)
    with open(path, "r+b") as raw:
        raw.seek(info.byte_offset + info.size // 3)
        raw.write(b"\xde\xad\xbe\xef" * 8)


@pytest.mark.parametrize("name", ["frames/t", "frames/B"])
def test_a_damaged_last_gzip_chunk_is_salvaged_with_a_warning(tmp_path, rig, name):
    """What a SIGKILL mid-write left in files of the former gzip writer: every other frame reads."""
    path = tmp_path / "rec.h5"
    rec = make_recording(rig, n=1000)
    with magrs.RecordingWriter(path, rig, compress=True, chunk_frames=256, with_pose=True) as w:
        w.append(rec.t, rec.B, pose=rec.pose)
    _damage_last_chunk(path, name)
    with pytest.warns(magrs.io.RecoveryWarning, match="recovered 768 of 1000 frames; the last 232"):
        back = magrs.read_recording(path)
    assert back.n_frames == 768 and back.unreadable_frames == 232
    np.testing.assert_array_equal(back.B, rec.B[:768])
    np.testing.assert_array_equal(back.pose, rec.pose[:768])


def test_damage_before_the_last_frames_is_refused(tmp_path, rig):
    path = tmp_path / "rec.h5"
    rec = make_recording(rig, n=6000)
    with magrs.RecordingWriter(path, rig, compress=True, chunk_frames=256) as w:
        w.append(rec.t, rec.B)
    with h5py.File(path, "r") as f:
        info = f["frames/B"].id.get_chunk_info(2)
    with open(path, "r+b") as raw:
        raw.seek(info.byte_offset + 10)
        raw.write(b"\x00" * 64)
    with pytest.raises(magrs.FormatError, match="/frames/B cannot be read from frame 512 on"):
        magrs.read_recording(path)


def test_frames_grown_but_never_written_are_dropped(tmp_path, rig):
    """A writer killed between growing the datasets and writing them: NaN (fill value) times at the end."""
    path = tmp_path / "rec.h5"
    rec = make_recording(rig, n=50)
    w = magrs.RecordingWriter(path, rig)
    w.append(rec.t, rec.B)
    for d in (w._t, w._b):
        d.resize(80, axis=0)
    w.close()
    with h5py.File(path) as f:
        assert f["frames/B"].compression is None and np.isnan(f["frames/t"][79])
    with pytest.warns(magrs.io.RecoveryWarning, match="recovered 50 of 80"):
        back = magrs.read_recording(path)
    np.testing.assert_array_equal(back.B, rec.B)


def test_write_recording_is_atomic(tmp_path, rig):
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, make_recording(rig, n=10))
    before = path.read_bytes()
    bad = make_recording(rig, n=10)
    bad.orientation = np.zeros((10, 4))  # refused mid-write (not unit quaternions)
    with pytest.raises(magrs.MagrsError):
        magrs.write_recording(path, bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.h5"]  # no temporary left behind


def test_write_poses_is_atomic(tmp_path):
    path = tmp_path / "poses.h5"
    magrs.write_poses(path, np.zeros((3, 6)), np.ones(3), np.ones(3, bool))
    before = path.read_bytes()
    with pytest.raises(magrs.FormatError, match="covariance"):
        magrs.write_poses(path, np.ones((3, 6)), np.ones(3), np.ones(3, bool), covariance=np.zeros((2, 6, 6)))
    assert path.read_bytes() == before and len(list(tmp_path.iterdir())) == 1


def test_masked_arrays_have_their_mask_honoured(rig):
    b = np.ma.masked_array(np.ones((4, 25, 3)), mask=False)
    b.mask[1, 3] = True
    rec = magrs.Recording(rig=rig, t=np.arange(4.0), B=b)
    assert type(rec.B) is np.ndarray and np.isnan(rec.B[1, 3]).all() and np.isfinite(rec.B[0]).all()
    with pytest.raises(magrs.FormatError, match="non-finite times"):
        magrs.Recording(rig=rig, t=np.ma.masked_array(np.arange(4.0), mask=[0, 1, 0, 0]), B=np.ones((4, 25, 3)))
    with pytest.raises(magrs.FormatError, match="B must hold real numbers, got dtype complex128"):
        magrs.Recording(rig=rig, t=np.arange(4.0), B=np.ones((4, 25, 3), complex))


def test_hostile_poses_files_are_refused_naming_the_item(tmp_path):
    path = tmp_path / "poses.h5"
    magrs.write_poses(path, np.zeros((3, 6)), np.ones(3), np.ones(3, bool))
    _corrupt(path, _swap("estimates/pose", np.array([b"x"] * 3)))
    with pytest.raises(magrs.FormatError, match="/estimates/pose has dtype"):
        magrs.read_poses(path)
    _corrupt(path, _group("estimates/pose"))
    with pytest.raises(magrs.FormatError, match="/estimates/pose is a group"):
        magrs.read_poses(path)


def test_a_simulated_set_written_in_chunks_is_atomic(tmp_path, rig):
    from magrs.physics.datasets import write_simulated_set

    path = tmp_path / "sim.h5"
    poses = np.tile([0.0, 0.0, 100.0, 0.0, 0.0, 1.0], (30, 1))
    b = magrs.simulate(rig, poses)
    write_simulated_set(path, rig, poses, b, chunk=10)
    before = path.read_bytes()
    b[25] = np.inf  # refused in the third chunk, after two were written
    with pytest.raises(magrs.FormatError, match="infinite"):
        write_simulated_set(path, rig, poses, b, chunk=10)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["sim.h5"]
    assert magrs.read_recording(path).n_frames == 30


@pytest.mark.parametrize("k", [1, 2])
def test_poses_writer_appends_what_read_poses_reads(tmp_path, k):
    """io.PosesWriter (``magrs track --out``): batches appended, one file of every row, K = 1 or K magnets."""
    from magrs.io import PosesWriter

    rng = np.random.default_rng(k)
    t = 9
    tail = (6,) if k == 1 else (k, 6)
    pose = rng.normal(size=(t, *tail))
    pose[3] = np.nan
    cov = rng.normal(size=(t, *tail[:-1], 6, 6))
    joint = rng.normal(size=(t, 6 * k, 6 * k))
    path = tmp_path / "live.h5"
    extra = {"covariance_joint": joint} if k > 1 else {}
    with PosesWriter(path, k, model="dipole (live)", covariance=True, fit_ok=True) as w:
        for lo, hi in ((0, 4), (4, 5), (5, 9)):
            w.append(pose[lo:hi], np.arange(lo, hi, dtype=float), np.ones(hi - lo, bool), covariance=cov[lo:hi],
                     fit_ok=np.arange(lo, hi) % 2 == 0, **{n: v[lo:hi] for n, v in extra.items()})  # fmt: skip
        with pytest.raises(magrs.FormatError, match=r"expected the items"):
            w.append(pose[:1], [0.0], [True])  # covariance and fit_ok missing
        with pytest.raises(magrs.FormatError, match=r"^pose: expected 1 frames"):
            w.append(pose[:2], [0.0], [True], covariance=cov[:1], fit_ok=[True], **{n: v[:1] for n, v in extra.items()})
    back = magrs.read_poses(path)
    np.testing.assert_array_equal(back.pose, pose)
    np.testing.assert_array_equal(back.covariance, cov)
    np.testing.assert_array_equal(back.residual_uT, np.arange(t, dtype=float))
    assert back.fit_ok.tolist() == (np.arange(t) % 2 == 0).tolist() and back.converged.all()
    assert back.n_magnets == k and back.model == "dipole (live)"
    if k > 1:
        np.testing.assert_array_equal(back.covariance_joint, joint)
    else:
        assert back.covariance_joint is None
    with PosesWriter(tmp_path / "empty.h5", k) as w:
        pass
    assert magrs.read_poses(tmp_path / "empty.h5").pose.shape == (0, *tail)


def test_k_magnet_reference_orientations_round_trip_and_are_checked(tmp_path):
    """FORMAT 1a: /frames/orientation (T, K, 4) beside (T, K, 6) poses; each quaternion turns e_z onto
    its own magnet's axis (checked against rotations written out here, not magrs' quaternion code)."""

    def about_x(deg):  # unit quaternion (w, x, y, z) of a turn about x, and the e_z it yields
        h = np.radians(deg) / 2
        return np.array([np.cos(h), np.sin(h), 0.0, 0.0]), np.array([0.0, -np.sin(2 * h), np.cos(2 * h)])

    rig = magrs.Rig(magrs.Rig.default().sensor_positions, magnets=[magrs.Magnet(), magrs.Magnet()])
    t = 5
    q = np.zeros((t, 2, 4))
    pose = np.zeros((t, 2, 6))
    for i in range(t):
        for j in range(2):
            q[i, j], axis = about_x(10.0 * i + 40.0 * j)
            pose[i, j] = [-30.0 + 60.0 * j, 10.0 * i, 100.0, *axis]
    q[2, 1] = np.nan  # unknown
    b = magrs.simulate(rig, pose)
    path = tmp_path / "k.h5"
    magrs.write_recording(path, magrs.Recording(rig=rig, t=np.arange(t) / 10.0, B=b, pose=pose, orientation=q))
    back = magrs.read_recording(path)
    assert back.orientation.shape == (t, 2, 4)
    np.testing.assert_allclose(back.orientation, q, atol=1e-12)
    swapped = q[:, ::-1].copy()  # magnet 1's orientation on magnet 0: refused, the frame and magnet named
    with pytest.raises(magrs.FormatError, match=r"/frames/orientation frame \d magnet [01] turns e_z 40 deg"):
        magrs.Recording(rig=rig, t=np.arange(t) / 10.0, B=b, pose=pose, orientation=swapped)
    with pytest.raises(magrs.FormatError, match=r"expected \(5, 2, 4\) like /frames/pose"):
        magrs.Recording(rig=rig, t=np.arange(t) / 10.0, B=b, pose=pose, orientation=q[:, 0])
    w = tmp_path / "w.h5"
    with magrs.io.RecordingWriter(w, rig, with_pose=True, with_orientation=True) as wr:
        wr.append(np.arange(t) / 10.0, b, pose=pose, orientation=q)
    np.testing.assert_allclose(magrs.read_recording(w).orientation, q, atol=1e-12)


def test_poses_writer_file_torn_mid_write_reads_its_complete_rows(tmp_path):
    """A live writer killed between its datasets' resizes leaves some one row longer: read_poses reads
    the rows every dataset holds, with a RecoveryWarning; a file written whole stays strict."""
    from magrs.io import PosesWriter, RecoveryWarning

    path = tmp_path / "torn.h5"
    pose = np.tile([1.0, 2.0, 90.0, 0.0, 0.0, 1.0], (6, 2, 1))
    with PosesWriter(path, 2, fit_ok=True) as w:
        w.append(pose, np.full(6, 0.3), np.ones(6, bool), fit_ok=np.ones(6, bool))
    with h5py.File(path, "a") as f:  # the state of a kill after the pose's resize, before residual_uT's
        f["estimates/pose"].resize(7, axis=0)
        f["estimates/fit_ok"].resize(7, axis=0)
    with pytest.warns(RecoveryWarning, match="without its last 1 rows"):
        back = magrs.read_poses(path)
    assert back.pose.shape == (6, 2, 6) and back.fit_ok.shape == (6,)
    np.testing.assert_array_equal(back.pose, pose)
    with h5py.File(path, "a") as f:
        del f.attrs["appended"]  # not a live writer's file: the shapes must agree
    with pytest.raises(magrs.FormatError, match=r"/estimates/residual_uT has shape \(6,\), expected \(7,\)"):
        magrs.read_poses(path)
