"""Lookup-table files (issue 13): every item checked on reading, each problem a FormatError
naming the item (also one line from the command line); the table written atomically."""

import json
import zipfile

import numpy as np
import pytest

import magrs
from magrs.cli.main import main
from magrs.errors import FormatError
from magrs.physics.datasets import fibonacci_sphere
from magrs.solve.lut import LookupTable, lut_grid

RIG = magrs.Rig.default()


def _table(**kw):
    xs, ys, zs = lut_grid(RIG, 40.0)
    ori = fibonacci_sphere(6)
    d = np.full((len(xs), len(ys), len(zs), len(ori), 3), 0.25)
    return LookupTable(xs, ys, zs, ori, d, np.zeros_like(d), RIG, model="t", **kw)


def _items(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path, edit):
    items = _items(path)
    edit(items)
    with open(path, "wb") as f:
        np.savez(f, **items)


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


def _drop(key):
    return lambda d: d.pop(key)


CASES = [
    ("object array", _set("x_mm", np.array([1.0, "a"], dtype=object)), "item x_mm: unreadable"),
    ("string version", _set("version", np.array("1")), "item version: expected an integer"),
    ("float version", _set("version", np.array(1.5)), "item version: expected an integer"),
    ("version 2", _set("version", np.array(2)), "item version: 2 is not supported"),
    ("negative k_orient", _set("k_orient", np.array(-3)), "item k_orient: must be an integer >= 1"),
    ("float k_orient", _set("k_orient", np.array(2.5)), "item k_orient: expected an integer"),
    ("bad rig JSON", _set("rig", np.array("{not json")), "item rig: not valid JSON"),
    ("rig a list", _set("rig", np.array("[1, 2]")), "item rig: expected a table"),
    ("rig missing positions", _set("rig", np.array('{"array": {}}')), "rig: missing key"),
    ("rig as numbers", _set("rig", np.arange(3.0)), "item rig: expected a text scalar"),
    ("NaN corrections", None, "item dpos_mm: must be finite"),
    ("wrong shape", None, "item rotvec_rad: expected shape"),
    ("decreasing axis", _set("z_mm", np.array([3.0, 2.0, 1.0])), "item z_mm: must be a non-empty, strictly"),
    ("string axis", _set("y_mm", np.array(["a", "b"])), "item y_mm: must hold real numbers"),
    ("zero orientation", None, "item orientations: must hold at least one non-zero axis"),
    ("NaN max angle", _set("max_angle_rad", np.array(np.nan)), "item max_angle_rad: must be > 0"),
    ("background shape", _set("background_uT", np.zeros((3, 3))), "item background_uT: expected shape (25, 3)"),
    ("base model not JSON", _set("base_model", np.array("{")), "item base_model: not valid JSON"),
    ("no dpos", _drop("dpos_mm"), "lookup table lacks dpos_mm"),
    ("no format", _drop("format"), "not a magrs lookup table"),
]


def _bad_table(tmp_path, case, edit):
    path = tmp_path / "lut.npz"
    _table(background_uT=np.zeros((25, 3))).save(path)
    if edit is None:
        items = _items(path)
        if case == "NaN corrections":
            items["dpos_mm"][0, 0, 0, 0, 0] = np.nan
        elif case == "wrong shape":
            items["rotvec_rad"] = items["rotvec_rad"][:, :, :, :2]
        else:
            items["orientations"][1] = 0.0
        with open(path, "wb") as f:
            np.savez(f, **items)
    else:
        _rewrite(path, edit)
    return path


@pytest.mark.parametrize(("case", "edit", "match"), CASES, ids=[c[0] for c in CASES])
def test_bad_items_are_format_errors_naming_the_item(tmp_path, case, edit, match):
    path = _bad_table(tmp_path, case, edit)
    with pytest.raises(FormatError) as e:
        LookupTable.load(path)
    assert match in str(e.value) and str(path) in str(e.value)


def test_a_npy_a_truncated_zip_and_a_folder_are_format_errors(tmp_path):
    npy = tmp_path / "lut.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(FormatError, match=r"a single \.npy array"):
        LookupTable.load(npy)
    good = tmp_path / "good.npz"
    _table().save(good)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(FormatError, match="not a readable lookup table"):
        LookupTable.load(cut)
    with pytest.raises(FormatError, match="lookup table"):
        LookupTable.load(tmp_path)
    with pytest.raises(FormatError, match="no such lookup table"):
        LookupTable.load(tmp_path / "missing.npz")


def test_a_corrupt_member_is_a_format_error_naming_it(tmp_path):
    path = tmp_path / "lut.npz"
    _table().save(path)
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("dpos_mm.npy")
    raw = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[start + 10 : start + 60] = b"\x00" * 50  # inside the deflated member
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="item dpos_mm: unreadable"):
        LookupTable.load(path)


def test_every_optional_item_round_trips(tmp_path):
    t = _table(background_uT=np.ones((25, 3)), base_model=json.dumps({"a": 1}), k_orient=2, max_angle_rad=0.5)
    t.save(tmp_path / "t.npz")
    u = LookupTable.load(tmp_path / "t.npz")
    assert (u.k_orient, u.max_angle_rad, u.base_model, u.model) == (2, 0.5, t.base_model, "t")
    np.testing.assert_array_equal(u.dpos_mm, t.dpos_mm)


def test_save_is_atomic(tmp_path):
    path = tmp_path / "t.npz"
    _table().save(path)
    before = path.read_bytes()
    bad = _table()
    bad.rig = "not a rig"  # to_dict fails in the middle of the write
    with pytest.raises(AttributeError):
        bad.save(path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["t.npz"]


def test_bad_table_through_the_command_one_line(tmp_path, capsys):
    path = _bad_table(tmp_path, "negative k_orient", _set("k_orient", np.array(-3)))
    pose = np.tile([0.0, 0.0, 100.0, 0.0, 0.0, 1.0], (4, 1))
    rec = tmp_path / "r.h5"
    magrs.write_recording(rec, magrs.Recording(rig=RIG, t=np.arange(4) / 100, B=magrs.simulate(RIG, pose)))
    rc = main(["localize", str(rec), "--lut", str(path), "--out", str(tmp_path / "o.h5")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "item k_orient" in err[0], err
    assert not (tmp_path / "o.h5").exists()
