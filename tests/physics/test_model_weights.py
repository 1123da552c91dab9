"""CalibratedModel.weights: the per-component LM weights by the rules of its docstring, checked
component by component against a plain loop."""

import dataclasses

import numpy as np
import pytest

import magrs
from magrs.evaluate.bench import bench_model


@pytest.mark.parametrize("clip_uT, masked", [(None, []), (500.0, [(3, 1), (20, 2)])])
def test_weights_zero_exactly_where_masked_clipped_or_not_finite(clip_uT, masked):
    rig = magrs.Rig.mlx_board()  # per-axis ranges and LSBs
    model, _ = bench_model(rig)
    model = dataclasses.replace(model, noise_uT=np.full((rig.n_sensors, 3), 0.4), clip_uT=clip_uT,
                                masked_axes=[(i % rig.n_sensors, a) for i, a in masked])  # fmt: skip
    rng = np.random.default_rng(1)
    b = rng.normal(0.0, 900.0, (40, rig.n_sensors, 3))
    b[rng.random(b.shape) < 0.05] = np.nan
    b[rng.random(b.shape) < 0.02] = -np.inf
    w = model.weights(b)
    rng_axes = np.broadcast_to(rig.range_uT_axes, (rig.n_sensors, 3))
    lsb = np.broadcast_to(rig.lsb_uT_axes, (rig.n_sensors, 3))
    for t, i, a in np.ndindex(*b.shape):
        v = b[t, i, a]
        limit = rng_axes[i, a] - 0.51 * lsb[i, a]
        if clip_uT:
            limit = min(limit, clip_uT - 0.51 * lsb[i, a])
        used = np.isfinite(v) and abs(v) < limit and (i, a) not in model.masked_axes
        assert w[t, i, a] == (1.0 / 0.4 if used else 0.0), (t, i, a, v)
