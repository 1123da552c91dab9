"""Outputs of ``train``, ``build-lut`` and ``evaluate`` (issue 13): checked before any work (an
output equal to an input, a missing or unwritable folder: one line, exit 2, inputs unchanged),
and written atomically (a failed write leaves the old file)."""

import os

import numpy as np
import pytest

import magrs
from magrs.cli.main import main

torch = pytest.importorskip("torch")

from magrs.learn.pirnet import Normalization, PIRNet, PIRNetConfig  # noqa: E402

RIG = magrs.Rig.default()


@pytest.fixture
def files(tmp_path):
    n = 6
    pose = np.tile([0.0, 0.0, 100.0, 0.0, 0.0, 1.0], (n, 1))
    rec = tmp_path / "real.h5"
    magrs.write_recording(
        rec, magrs.Recording(rig=RIG, t=np.arange(n) / 100, B=magrs.simulate(RIG, pose), pose=pose, config=np.arange(n))
    )
    model = tmp_path / "m.pt"
    PIRNet(PIRNetConfig(features=8, blocks=1, hidden=16), RIG, Normalization()).save(model)
    return rec, model


def _refused(capsys, match, *args):
    before = {p: p.read_bytes() for p in args if isinstance(p, os.PathLike) and p.is_file()}
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "Traceback" not in err[0], err
    assert match in err[0], err
    for p, raw in before.items():
        assert p.read_bytes() == raw, f"{p} changed"
    return err[0]


def test_train_refuses_its_input_and_a_missing_folder_before_training(tmp_path, capsys, files):
    rec, _ = files
    _refused(capsys, "is an input of this command", "train", "--real", rec, "--out", rec, "--seconds", 600)
    sim = tmp_path / "sim.h5"
    sim.write_bytes(rec.read_bytes())
    _refused(capsys, "is an input", "train", "--real", rec, "--sim", sim, "--out", sim, "--seconds", 600)
    _refused(capsys, "its folder does not exist", "train", "--real", rec, "--out", tmp_path / "no" / "m.pt")
    _refused(capsys, "a folder", "train", "--real", rec, "--out", tmp_path)


def test_build_lut_refuses_its_input_and_a_missing_folder_before_building(tmp_path, capsys, files):
    _, model = files
    _refused(capsys, "is an input of this command", "build-lut", "--pirnet", model, "--out", model)
    link = tmp_path / "link.npz"
    link.symlink_to(model)
    _refused(capsys, "is an input of this command", "build-lut", "--pirnet", model, "--out", link)
    _refused(capsys, "its folder does not exist", "build-lut", "--pirnet", model, "--out", tmp_path / "x" / "t.npz")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_build_lut_refuses_an_unwritable_folder(tmp_path, capsys, files):
    _, model = files
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        _refused(capsys, "cannot write there", "build-lut", "--pirnet", model, "--out", ro / "t.npz")
    finally:
        ro.chmod(0o700)


def test_evaluate_refuses_an_output_folder_that_would_replace_an_input(tmp_path, capsys, files):
    rec, _ = files
    out = tmp_path / "ev"
    out.mkdir()
    test = out / "table1.json"  # the test recording where evaluate would write its table
    test.write_bytes(rec.read_bytes())
    lut = tmp_path / "lut.npz"
    lut.write_bytes(b"never read")
    _refused(capsys, "is an input of this command", "evaluate", test, "--lut", lut, "--out-dir", out)
    fig = out / "fig9_speed.png"
    fig.write_bytes(rec.read_bytes())
    _refused(capsys, "is an input", "evaluate", rec, "--lut", lut, "--dynamic", fig, "--out-dir", out)
    _refused(capsys, "exists and is not a folder", "evaluate", rec, "--lut", lut, "--out-dir", rec)
    _refused(capsys, "cannot write there", "evaluate", rec, "--lut", lut, "--out-dir", tmp_path / "a" / "b")


def test_figures_and_tables_are_written_atomically(tmp_path):
    from magrs.evaluate.figures import _pyplot, _save

    path = tmp_path / "fig.png"
    path.write_bytes(b"old figure")
    fig = _pyplot().figure()
    fig.text(0.5, 0.5, r"$\frac{$")  # mathtext that fails while the figure is drawn
    with pytest.raises(ValueError):
        _save(fig, path)
    assert path.read_bytes() == b"old figure" and sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]
    ok = _pyplot().figure()
    _save(ok, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
