"""magrs.simulate with K magnets (poses (T, K, 6)) and the rig's list of magnets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import magrs

POSES = np.array(
    [
        [[-30.0, 20.0, 80.0, 0.0, 0.0, 1.0], [40.0, -30.0, 110.0, 0.6, 0.0, 0.8]],
        [[10.0, 10.0, 60.0, 1.0, 0.0, 0.0], [-50.0, 40.0, 130.0, 0.0, -0.6, 0.8]],
    ]
)


@pytest.mark.parametrize("model", ["dipole", "exact"])
@pytest.mark.parametrize("name", ["paper-5x5", "patch-4x4-bent"])
def test_superposition_each_magnet_its_own_body(model: str, name: str) -> None:
    base = magrs.Rig.named(name)
    mags = [base.magnet, magrs.Magnet("cylinder", 0.0, 4.0, 6.0, remanence_T=1.2)]
    rig = dataclasses.replace(base, magnets=mags)
    p = POSES.copy()
    if name == "patch-4x4-bent":
        p[..., :3] *= [0.4, 0.4, 0.5]
    both = magrs.simulate(rig, p, model)
    one = [magrs.simulate(dataclasses.replace(base, magnet=m), p[:, j], model) for j, m in enumerate(mags)]
    assert rig.n_magnets == 2 and rig.magnet == mags[0]
    np.testing.assert_allclose(both, one[0] + one[1], rtol=1e-12, atol=1e-9)
    assert not np.allclose(one[0], one[1])  # two different bodies


def test_one_magnet_rig_takes_its_magnet_k_times_and_noise_is_added_once() -> None:
    rig = magrs.Rig.default()
    sum_ = magrs.simulate(rig, POSES[:, :1]) + magrs.simulate(rig, POSES[:, 1:])
    np.testing.assert_allclose(magrs.simulate(rig, POSES), sum_, rtol=1e-12)
    many = np.repeat(POSES[:1], 4000, axis=0)
    noisy = magrs.simulate(rig, many, noise=True, seed=3) - magrs.simulate(rig, many)
    assert np.std(noisy) == pytest.approx(0.3, rel=0.02)
    clipped = magrs.simulate(rig, POSES, clip=True)
    assert np.abs(clipped).max() <= rig.sensor.range_uT


def test_errors_name_the_bad_item() -> None:
    rig = magrs.Rig.default()
    three = dataclasses.replace(rig, magnets=[magrs.Magnet()] * 3)
    with pytest.raises(magrs.MagrsError, match="rig lists 3"):
        magrs.simulate(three, POSES)
    with pytest.raises(magrs.MagrsError, match="effects"):
        magrs.simulate(rig, POSES, effects=[magrs.effects.BackgroundField(field_uT=(1.0, 0.0, 0.0))])
    bad = POSES.copy()
    bad[0, 1, 3:] = 0.0
    with pytest.raises(magrs.MagrsError, match="magnet 1 in frame 0"):
        magrs.simulate(rig, bad)


def test_rig_magnets_toml_and_replace(tmp_path) -> None:  # type: ignore[no-untyped-def]
    rig = magrs.Rig.default()
    two = dataclasses.replace(rig, magnets=[magrs.Magnet(), magrs.Magnet("sphere", 0.0, 3.0, 0.0)])
    two.save(tmp_path / "r.toml")
    text = (tmp_path / "r.toml").read_text()
    assert text.count("[[magnets]]") == 2 and "[magnet]" not in text
    assert magrs.Rig.load(tmp_path / "r.toml") == two
    assert rig.magnets == [rig.magnet] and "magnet" in rig.to_dict() and "magnets" not in rig.to_dict()
    m = magrs.Magnet("cylinder", 0.0, 5.0, 10.0)
    assert dataclasses.replace(rig, magnet=m).magnets == [m]  # one magnet: `magnet` is the one to set
    assert magrs.Rig(rig.sensor_positions, magnets=[m]).magnet == m
    d = two.to_dict()
    d["magnet"] = {"shape": "ring"}
    with pytest.raises(magrs.MagrsError, match="not both"):
        magrs.Rig.from_dict(d)
    with pytest.raises(magrs.MagrsError, match=r"magnet\.shape"):
        magrs.Magnet(shape="cone")  # a magnet is checked on construction
    bad = magrs.Magnet()
    bad.shape = "cone"  # and again in a rig
    with pytest.raises(magrs.MagrsError, match=r"magnets\[1\]"):
        magrs.Rig(rig.sensor_positions, magnets=[magrs.Magnet(), bad])
