"""Every bad input of issue 13 through the real command line: one line naming the item on
stderr, exit status 2, never a traceback; an output that is an input refused before any work."""

import copy
import json
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

import magrs
from magrs.cli.main import main
from magrs.physics.effects import model_spec
from magrs.physics.model import CalibratedModel

RIG = magrs.Rig.default()


def _recording(path, n=12, **kw):
    rng = np.random.default_rng(0)
    pose = np.tile([0.0, 0.0, 100.0, 0.0, 0.0, 1.0], (n, 1))
    b = magrs.simulate(RIG, pose) + rng.normal(0, 0.3, (n, 25, 3))
    rec = magrs.Recording(rig=RIG, t=np.arange(n) / 100.0, B=b, pose=pose, config=np.arange(n), **kw)
    magrs.write_recording(path, rec)
    return path


def _cli(capsys, *args):
    """``magrs ARGS`` in this process: (exit status, stderr lines). A traceback fails the test."""
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def _refused(capsys, match, *args):
    rc, err = _cli(capsys, *args)
    assert rc == 2, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert match in err[0], err
    return err[0]


def _mutated(tmp_path, mutate):
    path = _recording(tmp_path / "rec.h5")
    with h5py.File(path, "a") as f:
        mutate(f)
    return path


def _replace(name, data):
    def mutate(f):
        if name in f:
            del f[name]
        f[name] = data

    return mutate


def _as_group(name):
    def mutate(f):
        del f[name]
        f.create_group(name)

    return mutate


def _attr(node, key, value):
    return lambda f: f[node].attrs.__setitem__(key, value)


def _damage_middle_chunk(f):
    """gzip chunks, the third one overwritten with zeros (a corrupt chunk)."""
    b = f["frames/B"][...]
    del f["frames/B"]
    big = np.concatenate([b] * 500)[: len(b)]
    f.create_dataset("frames/B", data=big, chunks=(2, 25, 3), compression="gzip")


RECORDING_CASES = [
    ("string B", _replace("frames/B", np.array([b"abc"] * 12)), "/frames/B has dtype"),
    ("compound B", _replace("frames/B", np.zeros(12, dtype=[("a", "f8"), ("b", "f8")])), "/frames/B has dtype"),
    ("group B", _as_group("frames/B"), "/frames/B is a group"),
    ("complex B", _replace("frames/B", np.zeros((12, 25, 3), complex)), "/frames/B has dtype complex128"),
    ("string config", _replace("frames/config", np.array([b"x"] * 12)), "/frames/config has dtype"),
    ("noise string", _attr("array", "noise_uT", "high"), "'noise_uT' is malformed"),
    ("noise array", _attr("array", "noise_uT", np.ones(5)), "'noise_uT' is malformed"),
    ("moment string", _attr("magnet", "moment_Am2", "big"), "'moment_Am2' is malformed"),
    ("moment array", _attr("magnet", "moment_Am2", np.ones(2)), "'moment_Am2' is malformed"),
    ("workspace scalar", _attr("workspace", "min_mm", 1.0), "/workspace attrs min_mm and max_mm"),
    ("workspace string", _attr("workspace", "max_mm", "up"), "/workspace attrs min_mm and max_mm"),
    ("grid scalar", _attr("array", "grid_shape", 25), "'grid_shape' must be two integers"),
    ("shape not UTF-8", _attr("magnet", "shape", np.bytes_(b"\xff\xfe")), "'shape' is malformed"),
    ("version 1.7", lambda f: f.attrs.__setitem__("version", 1.7), "'version' is np.float64(1.7)"),
    ("infinite background", _replace("background/B", np.full((2, 25, 3), np.inf)), "/background/B holds infinite"),
    ("20 million frames declared", None, "declares 20000000 frames"),
    ("corrupt chunk", None, "/frames/B cannot be read from frame"),
]


def _forge_or_damage(tmp_path, name):
    path = _recording(tmp_path / "rec.h5", n=12)
    with h5py.File(path, "a") as f:
        t, b = f["frames/t"][...], f["frames/B"][...]
        for k in ("t", "B", "pose", "config"):
            del f[f"frames/{k}"]
        if name == "corrupt chunk":
            t, b = np.arange(9000) / 100.0, np.concatenate([b] * 750)
            f.create_dataset("frames/t", data=t)
            f.create_dataset("frames/B", data=b, chunks=(256, 25, 3), compression="gzip")
        else:
            f.create_dataset("frames/t", shape=(20_000_000,), chunks=(4096,), dtype="f8")
            f.create_dataset("frames/B", shape=(20_000_000, 25, 3), chunks=(4096, 25, 3), dtype="f8")
            f["frames/t"][:12] = t
    if name == "corrupt chunk":
        with h5py.File(path) as f:
            info = f["frames/B"].id.get_chunk_info(3)
        with open(path, "r+b") as raw:
            raw.seek(info.byte_offset + 5)
            raw.write(b"\x00" * 100)
    return path


@pytest.mark.parametrize(("case", "mutate", "match"), RECORDING_CASES, ids=[c[0] for c in RECORDING_CASES])
def test_bad_recordings_one_line_exit_2(tmp_path, capsys, case, mutate, match):
    path = _forge_or_damage(tmp_path, case) if mutate is None else _mutated(tmp_path, mutate)
    msg = _refused(capsys, match, "localize", path, "--out", tmp_path / "poses.h5")
    assert str(path) in msg and not (tmp_path / "poses.h5").exists()
    _refused(capsys, match, "diagnose", path, "--out", tmp_path / "diag")


def _model_doc():
    return CalibratedModel(rig=RIG, spec=model_spec(RIG), noise_uT=np.full((25, 3), 0.3)).to_dict()


def _with(key, value):
    def edit(d):
        d[key] = value
        return d

    return edit


def _without(key):
    def edit(d):
        d.pop(key)
        return d

    return edit


def _nan_strength(d):
    d["spec"]["source"]["strength_uT_mm3"] = float("nan")
    return d


def _nan_rig_moment(d):
    d["rig"]["magnet"]["moment_Am2"] = float("nan")
    return d


MODEL_CASES = [
    ("not UTF-8", b"\xff\xfe{}", "cannot read the model"),
    ("deep nesting", b"[" * 100_000 + b"]" * 100_000, "cannot read the model"),
    ("top-level list", b"[1, 2]", "expected a JSON object, got list"),
    ("no spec", _without("spec"), "missing or malformed item 'spec'"),
    ("no rig", _without("rig"), "missing or malformed item 'rig'"),
    ("masked_axes [-1, -1]", _with("masked_axes", [[-1, -1]]), "masked_axes entry [-1, -1] is out of range"),
    ("masked_axes [25, 0]", _with("masked_axes", [[25, 0]]), "masked_axes entry [25, 0] is out of range"),
    ("noise_uT 0", _with("noise_uT", 0), "noise_uT must be finite and > 0"),
    ("noise_uT string", _with("noise_uT", "low"), "noise_uT and clip_uT must be numbers"),
    ("noise_uT wrong shape", _with("noise_uT", [1.0, 2.0]), "noise_uT must be one sigma or (25, 3)"),
    ("clip_uT negative", _with("clip_uT", -5), "clip_uT must be a finite positive number"),
    ("clip_uT string", _with("clip_uT", "rail"), "noise_uT and clip_uT must be numbers"),
    ("NaN moment", _nan_strength, "spec/source/strength_uT_mm3 is not a finite number"),
    ("NaN rig moment", _nan_rig_moment, "magnet.moment_Am2: must be a finite moment > 0"),
    ("unknown nominal", _with("nominal", "quadrupole"), "nominal must be one of"),
]


def _model_file(tmp_path, edit):
    path = tmp_path / "model.json"
    if isinstance(edit, bytes):
        path.write_bytes(edit)
    else:
        path.write_text(json.dumps(edit(copy.deepcopy(_model_doc()))))
    return path


@pytest.mark.parametrize(("case", "edit", "match"), MODEL_CASES, ids=[c[0] for c in MODEL_CASES])
def test_bad_model_json_one_line_exit_2(tmp_path, capsys, case, edit, match):
    model = _model_file(tmp_path, edit)
    rec = _recording(tmp_path / "rec.h5")
    _refused(capsys, match, "localize", rec, "--model", model, "--out", tmp_path / "p.h5")
    # magrs track reads the model before it opens the port
    _refused(capsys, match, "track", tmp_path / "no-port", "--model", model)


RIG_CASES = [
    ("typo", 'name = "x"\n[sensor]\nrange_ut = 50\n[array]\npositions_mm = [[0, 0, 0], [1, 0, 0]]\n', "range_ut"),
    ("array a list", "array = [1, 2]\n", "[array] must be a table"),
    ("sensor a string", 'sensor = "QMC"\n[array]\npositions_mm = [[0, 0, 0]]\n', "[sensor] must be a table"),
    ("grid_shape [25]", "[array]\ngrid_shape = [25]\npositions_mm = [[0, 0, 0], [1, 0, 0]]\n", "grid_shape"),
    ("not UTF-8", b"\xff\xfe = 1\n", "cannot read it"),
    ("one point", "[array]\npositions_mm = [[5, 5, 0], [5, 5, 0], [5, 5, 0]]\n", "all 3 sensors at one point"),
    (
        "NaN moment",
        "[magnet]\nshape = 'ring'\nmoment_Am2 = nan\n[array]\npositions_mm = [[0, 0, 0], [9, 0, 0]]\n",
        "magnet.moment_Am2",
    ),
]


@pytest.mark.parametrize(("case", "text", "match"), RIG_CASES, ids=[c[0] for c in RIG_CASES])
def test_bad_rig_toml_one_line_exit_2(tmp_path, capsys, case, text, match):
    path = tmp_path / "rig.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    _refused(capsys, match, "rig", "--from", path)
    _refused(capsys, match, "localize", _recording(tmp_path / "rec.h5"), "--rig", path, "--out", tmp_path / "p.h5")


def test_out_equal_to_an_input_is_refused_before_any_work(tmp_path, capsys):
    rec = _recording(tmp_path / "a.h5")
    before = rec.read_bytes()
    _refused(capsys, "is an input of this command", "localize", rec, "--out", rec)
    os.link(rec, tmp_path / "hard.h5")
    _refused(capsys, "is an input of this command", "localize", rec, "--out", tmp_path / "hard.h5")
    _refused(capsys, "is an input of this command", "rig", "--from", rec, "--out", rec)
    rig = tmp_path / "rig.toml"
    RIG.save(rig)
    _refused(capsys, "is an input of this command", "simulate", "trajectory", "--rig", rig, "--out", rig)
    _refused(capsys, "is an input of this command", "record", tmp_path / "port", "--rig", rig, "--out", rig)
    _refused(
        capsys,
        "is an input",
        "record",
        tmp_path / "port",
        "--rig",
        rig,
        "--out",
        tmp_path / "o.h5",
        "--stats-json",
        rig,
    )
    shutil.copy(rec, tmp_path / "model.json")  # a recording that diagnose --out would replace
    _refused(capsys, "is an input", "diagnose", tmp_path / "model.json", "--out", tmp_path)
    assert rec.read_bytes() == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_an_unwritable_out_fails_before_the_work(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    _refused(capsys, "cannot write there", "localize", _recording(tmp_path / "a.h5"), "--out", ro / "p.h5")


def test_out_in_a_missing_folder_fails_before_the_work(tmp_path, capsys):
    _refused(
        capsys,
        "its folder does not exist",
        "localize",
        _recording(tmp_path / "a.h5"),
        "--out",
        tmp_path / "no" / "p.h5",
    )
    _refused(capsys, "its folder does not exist", "bench", "--json", tmp_path / "no" / "b.json")


def test_an_interrupted_localize_leaves_the_old_poses_file(tmp_path, capsys):
    """The poses file is written to a temporary file and renamed: a failure leaves the old one."""
    rec = _recording(tmp_path / "a.h5")
    out = tmp_path / "p.h5"
    assert _cli(capsys, "localize", rec, "--out", out)[0] == 0
    old = out.read_bytes()
    _refused(capsys, "--threads", "localize", rec, "--out", out, "--threads", "100000")
    assert out.read_bytes() == old and sorted(p.name for p in tmp_path.iterdir()) == ["a.h5", "p.h5"]


def test_threads_and_grid_beyond_the_limits(tmp_path, capsys):
    rec = _recording(tmp_path / "a.h5")
    _refused(capsys, "--threads: must be in [1,", "localize", rec, "--out", tmp_path / "p.h5", "--threads", "10000")
    _refused(capsys, "--threads: must be in [1,", "localize", rec, "--out", tmp_path / "p.h5", "--threads", "0")
    with pytest.raises(magrs.MagrsError, match="grid: 2000 x 2000 x 100 seeds, at most 100000"):
        magrs.localize(np.zeros((1, 25, 3)), RIG, grid=(2000, 2000, 100))
    with pytest.raises(magrs.MagrsError, match="threads: must be in"):
        magrs.localize(np.zeros((1, 25, 3)), RIG, threads=2**70)
    with pytest.raises(magrs.MagrsError, match="threads: must be in"):
        magrs.Tracker(RIG, threads=10_000)
    with pytest.raises(magrs.MagrsError, match="max_iterations: expected an integer"):
        magrs.localize(np.zeros((1, 25, 3)), RIG, max_iterations="many")
    with pytest.raises(magrs.MagrsError, match="n_starts: must be in"):
        magrs.localize(np.zeros((1, 25, 3)), RIG, n_starts=10**9)


def test_a_batch_beyond_the_memory_raises_memory_error_before_the_core(monkeypatch):
    b = np.broadcast_to(np.zeros((1, 25, 3)), (10**9, 25, 3))  # 600 GB once copied
    with pytest.raises(MemoryError, match="readings: needs 559 GiB"):
        magrs.localize(b, RIG)
    monkeypatch.setenv("MAGRS_MAX_BYTES", "100000")
    with pytest.raises(magrs.errors.ResourceError, match=r"readings \(1000 frames\): needs"):
        magrs.localize(np.zeros((1000, 25, 3)), RIG)


def test_diagnose_zero_frames_and_unknown_poses(tmp_path, capsys):
    empty = tmp_path / "empty.h5"
    magrs.write_recording(empty, magrs.Recording(rig=RIG, t=np.zeros(0), B=np.zeros((0, 25, 3))))
    _refused(capsys, "no frames, nothing to diagnose", "diagnose", empty, "--out", tmp_path / "d1")
    nan_pose = tmp_path / "nan.h5"
    with h5py.File(_recording(nan_pose), "a") as f:
        f["frames/pose"][...] = np.nan
    _refused(capsys, "no known reference pose", "diagnose", nan_pose, "--out", tmp_path / "d2")


def test_emulate_refuses_a_nan_clock_error(capsys):
    _refused(capsys, "clock_ppm: must be finite", "emulate", "--clock-ppm", "nan", "--frames", "1", "--no-wait")


def test_the_installed_command_prints_no_traceback(tmp_path):
    """The same through the real executable: a bad recording and a bad model."""
    bad = _mutated(tmp_path, _replace("frames/B", np.zeros((12, 25, 3), complex)))
    exe = [sys.executable, "-m", "magrs.cli"]
    p = subprocess.run([*exe, "localize", str(bad), "--out", str(tmp_path / "o.h5")], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    assert "/frames/B has dtype complex128" in p.stderr


def test_magnet_numbers_and_moments_are_checked_when_the_rig_is_built():
    pos = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    with pytest.raises(magrs.MagrsError, match=r"magnet\.outer_radius_mm: must be a number, got '10'"):
        magrs.Rig(sensor_positions=pos, magnet=magrs.Magnet(outer_radius_mm="10"))
    for bad in (float("nan"), 0.0, -1.0):
        with pytest.raises(magrs.MagrsError, match=r"magnet\.moment_Am2: must be a finite moment > 0"):
            magrs.Rig(sensor_positions=pos, magnet=magrs.Magnet(shape="ring", moment_Am2=bad))
    with pytest.raises(magrs.MagrsError, match="all 3 sensors at one point"):
        magrs.Rig(sensor_positions=np.full((3, 3), 7.0))


class _Diagnosis:
    """What magrs diagnose writes (Diagnosis.write), failing after ``fail_after`` files when set."""

    def __init__(self, text, fail_after=None):
        self.text, self.fail_after = text, fail_after

    def write(self, folder):
        paths = {}
        for k, (key, name) in enumerate((("report", "report.json"), ("model", "model.json"), ("html", "report.html"))):
            if self.fail_after == k:
                raise KeyboardInterrupt  # killed mid-write
            (folder / name).write_text(self.text)
            paths[key] = folder / name
        return paths


def test_a_diagnosis_folder_is_replaced_as_a_whole(tmp_path):
    from magrs.cli.main import write_diagnosis

    out = tmp_path / "diag"
    write_diagnosis(_Diagnosis("old"), str(out))
    with pytest.raises(KeyboardInterrupt):
        write_diagnosis(_Diagnosis("new", fail_after=2), str(out))
    assert {p.name: p.read_text() for p in out.iterdir()} == dict.fromkeys(
        ("report.json", "model.json", "report.html"), "old"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["diag"]  # no partial folder left
    write_diagnosis(_Diagnosis("new"), str(out))
    assert {p.read_text() for p in out.iterdir()} == {"new"}


def test_calibrated_localiser_checks_its_options():
    model = CalibratedModel(rig=RIG, spec=model_spec(RIG), noise_uT=np.full((25, 3), 0.3))
    b = magrs.simulate(RIG, np.array([[0.0, 0, 100, 0, 0, 1]]))
    with pytest.raises(magrs.MagrsError, match="max_iterations: "):
        magrs.localize(b, RIG, model=model, max_iterations=2**80)
    with pytest.raises(magrs.MagrsError, match="threads: must be in"):
        magrs.localize(b, RIG, model=model, threads=10**6)


def test_masked_readings_have_their_mask_honoured_by_localize():
    truth = np.array([[10.0, -5.0, 100.0, 0.0, 0.0, 1.0]])
    b = magrs.simulate(RIG, truth)
    mask = np.zeros_like(b, bool)
    mask[0, :5] = True
    bad = b.copy()
    bad[mask] = 1e4  # garbage under the mask: it must not reach the solver
    got = magrs.localize(np.ma.masked_array(bad, mask=mask), RIG)
    want = magrs.localize(np.where(mask, np.nan, b), RIG)
    np.testing.assert_array_equal(got.pose, want.pose)
    assert np.allclose(got.pose[0, :3], truth[0, :3], atol=1e-3)


def test_k_magnet_inputs_refused_by_name_where_one_magnet_is_all_that_acts(tmp_path, capsys):
    """docs/multi.md "what is supported with K magnets": the one-magnet paths refuse a K-magnet
    recording or option in one line naming it (K = 2 recording from magrs simulate --magnets 2)."""
    two = tmp_path / "two.h5"
    one = _recording(tmp_path / "one.h5")
    sim = ["simulate", "trajectory", "--magnets", "2", "--seconds", "0.5", "--rate", "20", "--out", str(two)]
    assert main(sim) == 0
    capsys.readouterr()
    _refused(capsys, "--magnets: the recording holds 2 magnets; give --magnets 2", "localize", two, "--out",
             tmp_path / "p.h5")  # fmt: skip
    _refused(capsys, "--sim " + str(two) + ": 2 magnets; PIRNet", "train", "--real", one, "--sim", two, "--out",
             tmp_path / "m.pt")  # fmt: skip
    _refused(capsys, "--real " + str(two) + ": 2 magnets; PIRNet", "train", "--real", two, "--out", tmp_path / "m.pt")
    _refused(capsys, "test " + str(two) + ": 2 magnets", "evaluate", two, "--lut", tmp_path / "t.npz", "--out-dir",
             tmp_path / "ev")  # fmt: skip
    _refused(capsys, "--bounded: not supported with K > 1 magnets", "localize", two, "--magnets", "2", "--bounded",
             "--out", tmp_path / "p.h5")  # fmt: skip
    for flag, value in (("--model", tmp_path / "model.json"), ("--pirnet", tmp_path / "p.pt"),
                        ("--lut", tmp_path / "t.npz")):  # fmt: skip
        _refused(capsys, f"{flag}: K > 1 magnets (n_magnets=2) take a source model only", "track", "/dev/null",
                 "--magnets", "2", flag, value)  # fmt: skip
    _refused(capsys, "--magnets: must be in [1, 8], got 0", "emulate", "--magnets", "0", "--frames", "1")
    three = tmp_path / "three.toml"
    magrs.Rig(RIG.sensor_positions, magnets=[magrs.Magnet()] * 3).save(three)
    _refused(capsys, "--magnets: 2 asked, the rig lists 3 magnets", "emulate", "--rig", three, "--magnets", "2")
