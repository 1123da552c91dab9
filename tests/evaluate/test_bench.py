"""magrs bench: the rows of the accurate paths, each beside the dipole of the same run (no timings asserted)."""

import json
import math

import magrs
from magrs.cli.bench_serial import serial_latency
from magrs.cli.main import main
from magrs.evaluate.bench import bench_model, run


def test_rows_of_the_accurate_paths_carry_their_dipole_and_ratio():
    lines = []
    fig = run(n_frames=60, scipy_frames=4, model_frames=30, exact_frames=4, echo=lines.append)
    names = [r["name"] for r in fig["rows"]]
    for part in ("calibrated model", "calibrated model, cold", "exact ring, warm", "exact ring, cold",
                 "Tracker.step, dipole", "Tracker.step, calibrated"):  # fmt: skip
        assert any(n.startswith(part) for n in names), (part, names)
    for r in fig["rows"]:
        assert r["us"] > 0 and r["dipole_us"] > 0 and math.isclose(r["ratio"], r["us"] / r["dipole_us"])
    text = "\n".join(lines)
    assert "PIRNet direct: skipped" in text and "| dipole, warm tracking" in text


def test_the_bench_model_is_what_diagnose_fits():
    rig = magrs.Rig.default()
    model, terms = bench_model(rig)
    assert set(model.effect_names) == {"background_field", "sensor_offset", "sensor_gain", "moment_scale"}
    b = magrs.simulate(rig, [[5.0, -3.0, 90.0, 0.0, 0.6, 0.8]], effects=terms)
    res = magrs.Tracker(rig, model=model).localize(b)
    assert magrs.pose_errors(res.pose, [[5.0, -3.0, 90.0, 0.0, 0.6, 0.8]])[0][0] < 1e-3


def test_serial_row_through_a_pseudo_terminal(tmp_path):
    stats = serial_latency(0.5)
    assert {"mean", "p50", "p99", "max", "lost"} <= set(stats)
    assert 0 < stats["p50"] <= stats["p99"] <= stats["max"]
    out = tmp_path / "b.json"
    argv = ["bench", "--frames", "40", "--scipy-frames", "3", "--model-frames", "20", "--exact-frames", "3"]
    assert main([*argv, "--serial", "0.3", "--json", str(out)]) == 0
    rows = {r["name"]: r for r in json.loads(out.read_text())["rows"]}
    assert any(n.startswith("serial packet-to-pose") for n in rows)
    busy = [r for n, r in rows.items() if n.startswith("serial packet-to-pose, busy poll")]
    assert len(busy) == 2 and all(r["us"] > 0 for r in busy)  # the busy-polling reader beside the default one
    cpu = [r["cpu_percent"] for n, r in rows.items() if "cpu_percent" in r]  # each reader's CPU, on its mean row
    assert len(cpu) == 2 and all(0 < c < 250 for c in cpu)
