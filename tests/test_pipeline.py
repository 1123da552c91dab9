"""The localisation pipeline (magrs.Tracker, python/magrs/pipeline.py) and
the documented table of flag combinations (docs/pipeline.md), walked through
``magrs localize``: each row acts (and says so) or exits 2 naming the flag."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import magrs
from magrs.cli import main
from magrs.physics import effects as fx
from magrs.solve.lut import build_lut

BG_uT = np.array([22.0, -6.0, -41.0])
DOC = Path(__file__).resolve().parents[1] / "docs" / "pipeline.md"


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), rng.uniform(70, 130, n)])
    u = rng.normal(size=(n, 3))
    u[:, 2] = np.abs(u[:, 2]) + 1.0
    return np.hstack([p, u / np.linalg.norm(u, axis=1, keepdims=True)])


def _calibrated(rig: magrs.Rig, bg=BG_uT) -> magrs.CalibratedModel:
    spec = fx.model_spec(rig, "dipole", [fx.BackgroundField(list(bg))])
    return magrs.CalibratedModel(rig=rig, spec=spec, noise_uT=np.full((rig.n_sensors, 3), 0.3))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A recording with a background, and every piece the table names."""
    d = tmp_path_factory.mktemp("pipeline")
    rig = magrs.Rig.default()
    truth = _poses(24, 0)
    b = magrs.simulate(rig, truth, effects=[fx.BackgroundField(list(BG_uT))], noise=True, seed=2)
    bg_block = np.broadcast_to(BG_uT, (20, rig.n_sensors, 3)) + np.random.default_rng(3).normal(0, 0.3, (20, 25, 3))
    rec = magrs.Recording(rig=rig, t=np.arange(len(b)) * 0.02, B=b, pose=truth, background=bg_block)
    magrs.write_recording(d / "rec.h5", rec)
    model = _calibrated(rig)
    model.save(d / "M.json")
    lut = build_lut(lambda p: magrs.simulate(rig, p), rig, step_mm=40.0, n_orientations=24)
    lut.save(d / "L.npz")
    lut.base_model = json.dumps(model.to_dict())
    lut.save(d / "LP.npz")
    magrs.Rig(rig.sensor_positions * 0.75, magnet=rig.magnet).save(d / "R.toml")
    files = {"M": d / "M.json", "L": d / "L.npz", "LP": d / "LP.npz", "R": d / "R.toml"}
    try:
        from magrs.learn.pirnet import Normalization, PIRNet, PIRNetConfig
    except ImportError:  # pragma: no cover - torch is part of the test install
        return d, files, rig, truth
    small = PIRNetConfig(features=8, blocks=1, hidden=16)
    PIRNet(small, rig, Normalization.for_rig(rig, 100.0, 5.0)).save(d / "P.pt")
    PIRNet(small, rig, Normalization.for_rig(rig, 100.0, 5.0), base=model).save(d / "PP.pt")
    files.update(P=d / "P.pt", PP=d / "PP.pt")
    return d, files, rig, truth


def _table() -> list[tuple[str, str, str]]:
    rows = []
    for line in DOC.read_text().splitlines():
        m = re.match(r"^\| (.+?) \| (acts|refused) \| `(.+)` \|$", line)
        if m:
            flags = "" if m.group(1) == "(none)" else m.group(1).strip("`")
            rows.append((flags, m.group(2), m.group(3)))
    return rows


TABLE = _table()


def test_the_documented_table_is_there():
    assert len(TABLE) >= 35
    assert {o for _, o, _ in TABLE} == {"acts", "refused"}


@pytest.mark.parametrize(("flags", "outcome", "evidence"), TABLE, ids=[r[0] or "none" for r in TABLE])
def test_every_flag_acts_or_is_refused(world, capsys, flags, outcome, evidence):
    d, files, _, _ = world
    if any(tok in ("P", "PP") for tok in flags.split()) and "P" not in files:
        pytest.skip("torch is not installed")
    argv = ["localize", str(d / "rec.h5"), "--out", str(d / "o.h5")]
    argv += [str(files.get(tok, tok)) for tok in flags.split()]
    code = main(argv)
    out, err = capsys.readouterr()
    if outcome == "acts":
        assert code == 0, err
        assert evidence in out, out
        est = magrs.read_poses(d / "o.h5")
        assert est.pose.shape == (24, 6) and np.isfinite(est.pose).all()
    else:
        assert code == 2, out
        assert evidence in err and "Traceback" not in err, err


def test_refit_background_on_a_calibrated_model_acts(world):
    """A model.json re-used after the rig was moved (the ambient field changed):
    --fit-background re-fits the model's field and the poses recover."""
    d, _files, rig, truth = world
    stale = _calibrated(rig, BG_uT + np.array([15.0, -10.0, 8.0]))
    rec = magrs.read_recording(d / "rec.h5")
    before = magrs.Tracker(rig, model=stale).localize(rec.B)
    refit = magrs.Tracker(rig, model=stale, fit_background=True)
    after = refit.localize(rec.B)
    e0 = magrs.pose_errors(before.pose, truth)[0].mean()
    e1 = magrs.pose_errors(after.pose, truth)[0].mean()
    fitted = refit.model.effect("background_field")
    assert fitted is not None
    assert np.allclose(fitted["params"]["field_uT"], BG_uT, atol=0.3), fitted
    assert e1 < 0.2 < e0, (e0, e1)


def test_step_follows_the_batch(world):
    """Live steps give the poses of the batch (same LM, warm-started)."""
    d, files, rig, _truth = world
    rec = magrs.read_recording(d / "rec.h5")
    for kw in ({}, {"model": files["M"]}, {"lut": files["L"]}):
        tracker = magrs.Tracker(rig, **kw)
        batch = tracker.localize(rec.B if kw.get("model") else rec.B - BG_uT)
        tracker.reset()
        b = rec.B if kw.get("model") else rec.B - BG_uT
        steps = [tracker.step(f) for f in b]
        live = np.array([s.pose for s in steps])
        assert all(isinstance(s, magrs.StepResult) for s in steps)
        assert np.abs(live - batch.pose).max() < 1e-4, kw
        assert steps[-1].covariance.shape == (6, 6) and steps[-1].converged


def test_step_without_enough_readings_restarts(world):
    _, _, rig, truth = world
    tracker = magrs.Tracker(rig)
    b = magrs.simulate(rig, truth[:2])
    assert tracker.step(b[0]).converged
    empty = tracker.step(np.full((25, 3), np.nan))
    assert np.isnan(empty.pose).all() and not empty.converged
    assert tracker.step(b[1]).converged  # cold again


def test_api_refusals_name_the_argument(world):
    _d, files, rig, _ = world
    with pytest.raises(magrs.MagrsError, match="source"):
        magrs.Tracker(rig, source="nope")
    with pytest.raises(magrs.MagrsError, match="source"):
        magrs.Tracker(rig, source="exact", model=files["M"])
    with pytest.raises(magrs.MagrsError, match="fit_background"):
        magrs.Tracker(rig, model=files["M"], fit_background=True).step(np.zeros((25, 3)))
    with pytest.raises(magrs.MagrsError, match="frame_uT"):
        magrs.Tracker(rig).step(np.zeros((24, 3)))
    other = magrs.Rig(rig.sensor_positions[:16], magnet=rig.magnet)
    with pytest.raises(magrs.MagrsError, match="model: made for 25 sensors"):
        magrs.Tracker(other, model=files["M"])


def test_localize_takes_a_calibrated_model(world):
    """magrs.localize(model=...) accepts a source name, a CalibratedModel or a path: one result type."""
    d, files, rig, truth = world
    rec = magrs.read_recording(d / "rec.h5")
    by_path = magrs.localize(rec.B, rig, model=str(files["M"]))
    by_obj = magrs.localize(rec.B, rig, model=magrs.CalibratedModel.load(files["M"]))
    assert isinstance(by_path, magrs.Localization)
    assert np.allclose(by_path.pose, by_obj.pose)
    assert magrs.pose_errors(by_path.pose, truth)[0].mean() < 0.2
    with pytest.raises(magrs.MagrsError, match="n_starts"):
        magrs.localize(rec.B, rig, model=files["M"], n_starts=5)


def test_calibrated_model_round_trip_and_checks(tmp_path):
    rig = magrs.Rig.default()
    m = _calibrated(rig)
    m.save(tmp_path / "m.json")
    back = magrs.CalibratedModel.load(tmp_path / "m.json")
    assert back == m and back.effect_names == ["background_field"]
    doc = m.to_dict()
    for bad, match in (
        ({**doc, "version": 7}, "version 1"),
        ({**doc, "noise_uT": 0.0}, "noise_uT"),
        ({**doc, "masked_axes": [[-1, -1]]}, "masked_axes"),
        ({**doc, "masked_axes": [[25, 0]]}, "masked_axes"),
        ({k: v for k, v in doc.items() if k != "spec"}, "spec"),
        ([1, 2], "JSON object"),
    ):
        with pytest.raises(magrs.MagrsError, match=match):
            magrs.CalibratedModel.from_dict(bad)
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(magrs.MagrsError, match="cannot read"):
        magrs.CalibratedModel.load(tmp_path / "bin.json")


def test_saturated_components_stay_out_after_the_background_is_subtracted(world):
    """A reading clipped at the range is left out before the background is subtracted
    (else clipped-minus-background looks like a real reading)."""
    _d, files, rig, _ = world
    near = np.array([[5.0, 5.0, 22.0, 0.0, 0.0, 1.0]])
    b = magrs.simulate(rig, near, effects=[fx.BackgroundField(list(BG_uT))], clip=True)
    assert np.any(np.abs(b) >= rig.sensor.range_uT)
    tracker = magrs.Tracker(rig, lut=files["L"])
    bg = np.broadcast_to(BG_uT, (25, 3))
    left_out = np.where(np.abs(b) >= rig.sensor.range_uT, np.nan, b)
    got = tracker.localize(b, background_uT=bg).pose
    want = tracker.localize(left_out, background_uT=bg).pose
    assert np.allclose(got, want, equal_nan=True) and np.isfinite(got).all()
    assert np.allclose(tracker.step(b[0]).pose, tracker.localize(left_out).pose[0], atol=1e-6)


def test_every_batch_is_refitted(world):
    d, files, rig, truth = world
    rec = magrs.read_recording(d / "rec.h5")
    tracker = magrs.Tracker(rig, model=files["M"], fit_background=True)
    tracker.localize(rec.B)
    shift = np.array([30.0, -20.0, 10.0])
    moved = tracker.localize(rec.B + shift)
    fitted = tracker.model.effect("background_field")
    assert fitted is not None and np.allclose(fitted["params"]["field_uT"], BG_uT + shift, atol=0.3)
    assert magrs.pose_errors(moved.pose, truth)[0].mean() < 0.2


def test_a_frame_without_readings_does_not_abort_a_refit(world):
    d, files, rig, _ = world
    b = magrs.read_recording(d / "rec.h5").B.copy()
    b[3] = np.nan
    res = magrs.Tracker(rig, model=files["M"], fit_background=True).localize(b)
    assert np.isnan(res.pose[3]).all() and not res.converged[3] and res.termination[3] == "non_finite_start"
    assert np.isfinite(np.delete(res.pose, 3, axis=0)).all()


def test_pieces_for_other_sensor_positions_are_refused(world):
    _d, files, _rig, _ = world
    other = magrs.Rig.load(files["R"])
    for kw in ({"lut": files["L"]}, {"model": files["M"]}, {"lut": files["LP"]}):
        with pytest.raises(magrs.MagrsError, match="other sensor positions"):
            magrs.Tracker(other, **kw)
    with pytest.raises(magrs.MagrsError, match="other sensor positions"):
        magrs.localize(np.zeros((1, 25, 3)), other, model=files["M"])


def test_no_solution_results_are_independent(world):
    _, _, rig, _ = world
    tracker = magrs.Tracker(rig)
    a = tracker.step(np.full((25, 3), np.nan))
    a.pose[0] = 5.0
    assert np.isnan(tracker.step(np.full((25, 3), np.nan)).pose[0])


def test_options_are_checked(world):
    _d, files, rig, _ = world
    for kw, match in (({"threads": -1}, "threads"), ({"threads": 2.5}, "threads"), ({"fit_background": "no"},
                      "fit_background"), ({"min_components": "x"}, "min_components"), ({"init": np.zeros((3, 6))},
                      "init")):  # fmt: skip
        with pytest.raises(magrs.MagrsError, match=match):
            magrs.Tracker(rig, **kw)
    tracker = magrs.Tracker(rig)
    b = np.zeros((2, 25, 3))
    for kw, match in (({"chunk": 0}, "chunk"), ({"t": [0.0, np.nan]}, "t: expected"), ({"progress": 3}, "progress"),
                      ({"track": "no"}, "track")):  # fmt: skip
        with pytest.raises(magrs.MagrsError, match=match):
            tracker.localize(b, **kw)
    with pytest.raises(magrs.MagrsError, match="frame_uT"):
        tracker.step("x")
    with pytest.raises(magrs.MagrsError, match="refit"):
        magrs.Tracker(rig, model=files["M"]).refit(b)
    with pytest.raises(magrs.MagrsError, match="max_iterations"):
        magrs.localize(b, rig, model=files["M"], max_iterations=0)


def test_model_json_types_are_checked(tmp_path):
    doc = _calibrated(magrs.Rig.default()).to_dict()
    for bad, match in (
        ({**doc, "reference_frame": "false"}, "reference_frame"),
        ({**doc, "clip_uT": True}, "clip_uT"),
        ({**doc, "masked_axes": [["1", "2"]]}, "masked_axes"),
        ({**doc, "noise_uT": [0.3, 0.3]}, "noise_uT"),
    ):
        with pytest.raises(magrs.MagrsError, match=match):
            magrs.CalibratedModel.from_dict(bad)
    spec = {k: v for k, v in doc["spec"].items() if k != "effects"}
    assert magrs.CalibratedModel.from_dict({**doc, "spec": spec}).effect_names == []
    with pytest.raises(magrs.MagrsError, match="cannot write"):
        magrs.CalibratedModel.from_dict(doc).save(tmp_path / "no" / "m.json")


def test_outputs_are_checked_before_the_work(world, capsys):
    d, files, _, _ = world
    rec = str(d / "rec.h5")
    before = (d / "rec.h5").read_bytes()
    assert main(["localize", rec, "--out", rec]) == 2
    assert "is an input" in capsys.readouterr().err and (d / "rec.h5").read_bytes() == before
    assert main(["localize", rec, "--out", str(d / "nowhere" / "o.h5")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["localize", rec, "--out", str(d / "o.h5"), "--model", str(files["M"])]) == 0
    assert magrs.read_poses(d / "o.h5") is not None
    import h5py

    with h5py.File(d / "o.h5") as f:
        assert f.attrs["frame"] == "array"
