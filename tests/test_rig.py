import math

import numpy as np
import pytest

import magrs
from magrs.rig import MU0


def test_default_is_the_papers_rig(rig):
    assert rig.n_sensors == 25
    xs = np.unique(rig.sensor_positions[:, 0])
    np.testing.assert_allclose(xs, [-80, -40, 0, 40, 80])
    np.testing.assert_allclose(np.unique(rig.sensor_positions[:, 1]), [-80, -40, 0, 40, 80])
    assert np.all(rig.sensor_positions[:, 2] == 0)
    # row-major, x fastest
    np.testing.assert_allclose(rig.sensor_positions[1], [-40, -80, 0])
    np.testing.assert_allclose(rig.sensor_positions[5], [-80, -40, 0])
    assert rig.sensor.name == "QMC5883L"
    assert rig.sensor.range_uT == 800
    assert rig.sensor.lsb_uT == pytest.approx(100 / 3000)  # 3000 LSB/G
    assert rig.sensor.noise_uT == 0.3
    m = rig.magnet
    assert (m.shape, m.inner_radius_mm, m.outer_radius_mm, m.length_mm, m.remanence_T) == ("ring", 5, 10, 10, 1.35)
    assert rig.workspace.min_mm == (-80, -80, 60) and rig.workspace.max_mm == (80, 80, 140)


def test_moment_from_geometry_and_remanence(rig):
    v_m3 = math.pi * (0.010**2 - 0.005**2) * 0.010
    m = 1.35 / MU0 * v_m3
    assert rig.magnet.moment == pytest.approx(m, rel=1e-12)
    # k = mu0 m / 4 pi in uT mm^3: on-axis field 2k/r^3 at r = 100 mm in uT
    b_axis_T = 2 * 1e-7 * m / 0.1**3
    assert 2 * rig.magnet.strength_uT_mm3 / 100.0**3 == pytest.approx(b_axis_T * 1e6, rel=1e-12)


def test_toml_round_trip(tmp_path, rig):
    rig.magnet.remanence_T = 1.3
    rig.sensor.noise_uT = 0.25
    path = tmp_path / "rig.toml"
    rig.save(path)
    back = magrs.Rig.load(path)
    assert back == rig
    assert back.grid_shape == (5, 5)
    assert "remanence_T = 1.3" in path.read_text()


def test_bad_rigs_name_the_field(tmp_path):
    with pytest.raises(magrs.MagrsError, match="sensor_positions"):
        magrs.Rig(sensor_positions=np.zeros((4, 2)))
    with pytest.raises(magrs.MagrsError, match="sensor 1"):
        magrs.Rig(sensor_positions=[[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(magrs.MagrsError, match="grid_shape"):
        magrs.Rig(sensor_positions=np.zeros((4, 3)), grid_shape=(3, 3))
    with pytest.raises(ValueError, match="inner_radius_mm"):
        magrs.Rig(sensor_positions=np.zeros((1, 3)), magnet=magrs.Magnet(inner_radius_mm=12))
    with pytest.raises(magrs.MagrsError, match="moment_Am2"):
        magrs.Rig(sensor_positions=np.zeros((1, 3)), magnet=magrs.Magnet(shape="dipole"))
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[sensor]\nrange_uT = 800\n")
    with pytest.raises(magrs.MagrsError, match="array"):
        magrs.Rig.load(bad)
    bad.write_text("this is = = not toml")
    with pytest.raises(magrs.MagrsError, match="TOML"):
        magrs.Rig.load(bad)


def test_grid_constructor():
    r = magrs.Rig.grid(3, 4, 25.0)
    assert r.n_sensors == 12 and r.grid_shape == (3, 4)
    np.testing.assert_allclose(r.sensor_positions[0], [-37.5, -25.0, 0])


MAGNET_CASES = [
    ({"moment_Am2": float("nan")}, "magnet.moment_Am2: must be a finite moment > 0"),
    ({"moment_Am2": 0.0}, "magnet.moment_Am2: must be a finite moment > 0"),
    ({"moment_Am2": -0.5}, "magnet.moment_Am2: must be a finite moment > 0"),
    ({"moment_Am2": "1.2"}, "magnet.moment_Am2: must be a number"),
    ({"outer_radius_mm": "10"}, "magnet.outer_radius_mm: must be a number"),
    ({"length_mm": True}, "magnet.length_mm: must be a number"),
    ({"length_mm": float("inf")}, "magnet.length_mm: must be finite"),
    ({"remanence_T": float("nan")}, "magnet.remanence_T: must be finite"),
    ({"remanence_T": -1.0}, "magnet.remanence_T: must be finite and > 0"),
    ({"shape": "cylinder", "inner_radius_mm": -2.0}, "magnet.inner_radius_mm: a size must be >= 0 mm"),
    ({"shape": "sphere", "outer_radius_mm": -3.0}, "magnet.outer_radius_mm: a size must be >= 0 mm"),
    ({"inner_radius_mm": 12.0}, "magnet.inner_radius_mm: a ring needs 0 < inner_radius_mm < outer_radius_mm"),
    ({"shape": "cone"}, "magnet.shape: must be one of"),
    ({"shape": 3}, "magnet.shape: must be one of"),
    ({"shape": "dipole"}, "magnet.moment_Am2: a dipole magnet needs a finite moment > 0"),
]


@pytest.mark.parametrize(("kw", "match"), MAGNET_CASES, ids=[str(c[0]) for c in MAGNET_CASES])
def test_a_magnet_checks_its_values_on_construction(kw, match):
    with pytest.raises(magrs.MagrsError) as e:
        magrs.Magnet(**kw)
    assert match in str(e.value)


def test_a_magnet_stores_numbers_as_float():
    m = magrs.Magnet(outer_radius_mm=np.float32(12.0), length_mm=np.int64(8), moment_Am2=1)
    assert all(type(getattr(m, k)) is float for k in ("outer_radius_mm", "length_mm", "moment_Am2"))
    assert m == magrs.Magnet(outer_radius_mm=12.0, length_mm=8.0, moment_Am2=1.0)


def test_rig_save_is_atomic(tmp_path, rig):
    path = tmp_path / "rig.toml"
    rig.save(path)
    before = path.read_bytes()
    bad = magrs.Rig.default()
    bad.sensor_positions = "not an array"  # to_dict fails: nothing written
    with pytest.raises(AttributeError):
        bad.save(path)
    odd = magrs.Rig.default()
    odd.name = "lone surrogate \udc80"  # the TOML text is made; writing it fails after the file is opened
    with pytest.raises(UnicodeEncodeError):
        odd.save(path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["rig.toml"]
    with pytest.raises(magrs.MagrsError, match="is a folder"):
        rig.save(tmp_path)
    with pytest.raises(magrs.MagrsError, match="cannot write there"):
        rig.save(tmp_path / "missing" / "rig.toml")


def test_an_infinite_grid_shape_is_a_magrs_error(tmp_path):
    path = tmp_path / "rig.toml"
    magrs.Rig.default().save(path)
    path.write_text(path.read_text().replace("grid_shape = [", "grid_shape = [inf, "))  # TOML has inf
    with pytest.raises(magrs.MagrsError, match="grid_shape"):
        magrs.Rig.load(path)
