"""A candidate with nothing to fit (the magnet body the rig declares) is fitted
before the terms with parameters can take its residual. Independent seed 36:
a ring magnet over a steel plate 9 mm down; fitted after the plate, the offsets
and a marker offset of a few mm (which mimic the near field of the ring), the
body no longer fitted, and the search needed two more expansions (and 75
sensor gains) to reach the noise, or ran out of budget with ``marker_offset``
claimed."""

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like

PLATE = fx.SoftIronImage(-9.1, 0.58)
TRUE = {"finite_magnet_size", "soft_iron_image", "moment_scale", "background_field"}


def _ring_over_a_plate():
    rig = magrs.Rig.default()  # a ring magnet (5/10 mm radii, 10 mm long)
    assert rig.magnet.shape == "ring"
    effects = [PLATE, fx.MomentScale(0.977), fx.BackgroundField([-32.4, -1.3, -5.9])]
    return measured_like(rig, effects, seed=1, n_configs=144, repeats=10, model="exact")


def test_the_magnet_body_is_fitted_before_a_marker_offset_takes_its_residual():
    m = _ring_over_a_plate()
    # a budget of 8 joint fits (deterministic, unlike the time budget): enough when the body
    # goes in first; a search that takes the marker offset first spends it before the body
    d = diagnose(m.recording, max_fits=8)
    names = {e["name"] for e in d.effects} - {"saturation"}
    assert names == TRUE, (names, d.search)
    assert d.search["stopped"] == "chi2_target reached", d.search
    assert d.after["chi2_per_dof"] < 1.1
    plate = next(e for e in d.effects if e["name"] == "soft_iron_image")["params"]
    assert abs(plate["plane_z_mm"] - PLATE.plane_z_mm) < 0.5 and abs(plate["strength"] - PLATE.strength) < 0.02
    assert "marker_offset" not in {r["name"] for r in d.rejected}, d.rejected  # never accepted, so never dropped
    loc = d.localization
    assert loc is not None and np.isfinite(loc["after"]["pos_mm"])
