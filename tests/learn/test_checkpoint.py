"""PIRNet checkpoints (issue 13): opened with weights_only=True only, every item checked, each
problem a FormatError naming the item (one line from the command line), never torch's advice
to retry with weights_only=False; the model written atomically."""

import copy

import numpy as np
import pytest

import magrs
from magrs.cli.main import main
from magrs.errors import FormatError

torch = pytest.importorskip("torch")

from magrs.learn.pirnet import Normalization, PIRNet, PIRNetConfig, load_pirnet  # noqa: E402

RIG = magrs.Rig.default()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("ck") / "m.pt"
    torch.manual_seed(0)
    PIRNet(PIRNetConfig(features=8, blocks=1, hidden=16), RIG, Normalization()).save(path)
    return path


def _first_weight(d):
    return next(iter(d["state_dict"]))


def _nan_weight(d):
    d["state_dict"][_first_weight(d)][...] = float("nan")


def _wrong_shape(d):
    d["state_dict"][_first_weight(d)] = torch.zeros(3)


def _missing_weight(d):
    d["state_dict"].pop(_first_weight(d))


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


def _set_in(table, key, value):
    return lambda d: d[table].__setitem__(key, value)


CASES = [
    ("string rig", _set("rig", "rig.toml"), "item rig: expected a table, got str"),
    ("rig without positions", _set("rig", {"array": {}}), "rig: missing key"),
    ("NaN weights", _nan_weight, "holds NaN or infinite weights"),
    ("wrong weight shape", _wrong_shape, "item state_dict: does not fit the architecture (size mismatch"),
    ("missing weight", _missing_weight, "item state_dict: does not fit the architecture"),
    ("weights a list", _set("state_dict", [1, 2]), "item state_dict: expected a table"),
    ("weight a number", lambda d: d["state_dict"].__setitem__("x", 3.0), "expected a tensor"),
    ("string version", _set("version", "1"), "item version: version '1' is not supported"),
    ("bool version", _set("version", True), "item version: version True is not supported"),
    ("unknown arch", _set("arch", "transformer"), "item arch: must be one of"),
    ("huge network", _set_in("config", "features", 10**9), "item config.features: must be an integer in"),
    ("negative blocks", _set_in("config", "blocks", -1), "item config.blocks: must be an integer in"),
    ("string hidden", _set_in("config", "hidden", "64"), "item config.hidden: must be an integer"),
    ("unknown config key", _set_in("config", "dropout", 0.1), "item config: unknown key 'dropout'"),
    ("config grid of another rig", _set_in("config", "rows", 4), "item config: config: grid 4x5"),
    ("NaN normalisation", _set_in("normalization", "b_scale_uT", float("nan")), "normalization.b_scale_uT"),
    ("zero scale", _set_in("normalization", "pos_scale_mm", (0.0, 1.0, 1.0)), "normalization.pos_scale_mm"),
    ("short centre", _set_in("normalization", "pos_center_mm", (0.0, 1.0)), "normalization.pos_center_mm"),
    ("background shape", _set("background_uT", [[1.0, 2.0]]), "item background_uT: expected finite numbers"),
    ("NaN background", _set("background_uT", np.full((25, 3), np.nan).tolist()), "item background_uT"),
    ("base model number", _set("base_model", 3), "item base_model: expected a JSON string"),
    ("base model not JSON", _set("base_model", "{"), "item base_model: not valid JSON"),
    ("base model no spec", _set("base_model", "{}"), "item base_model"),
    ("info a list", _set("info", [1]), "item info: expected a table"),
    ("no normalisation", lambda d: d.pop("normalization"), "PIRNet model lacks normalization"),
    ("not a dict", None, "not a magrs PIRNet model (a list"),
]


def _bad(tmp_path, saved, edit):
    d = torch.load(saved, weights_only=True)
    d = copy.deepcopy(d)
    if edit is None:
        d = [d]
    else:
        edit(d)
    path = tmp_path / "bad.pt"
    torch.save(d, path)
    return path


@pytest.mark.parametrize(("case", "edit", "match"), CASES, ids=[c[0] for c in CASES])
def test_bad_items_are_format_errors_naming_the_item(tmp_path, saved, case, edit, match):
    path = _bad(tmp_path, saved, edit)
    with pytest.raises(FormatError) as e:
        load_pirnet(path)
    msg = str(e.value)
    assert match in msg and str(path) in msg and "\n" not in msg, msg


class _Gadget:
    """Something that is not weights (a pickled object)."""


def test_unsafe_truncated_and_corrupt_files_never_advise_weights_only_false(tmp_path, saved):
    obj = tmp_path / "obj.pt"
    torch.save({"format": "magrs-pirnet", "x": _Gadget()}, obj)
    raw = saved.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(raw[: len(raw) // 2])
    flipped = tmp_path / "flip.pt"
    mid = len(raw) // 3
    flipped.write_bytes(raw[:mid] + bytes(b ^ 0xFF for b in raw[mid : mid + 64]) + raw[mid + 64 :])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x80\x02}q\x00.")  # a plain pickle, not a torch zip
    for path in (obj, cut, flipped, junk):
        with pytest.raises(FormatError) as e:
            load_pirnet(path)
        msg = str(e.value)
        assert str(path) in msg and "weights_only" not in msg and "\n" not in msg, msg
    with pytest.raises(FormatError, match="objects other than tensors"):
        load_pirnet(obj)
    with pytest.raises(FormatError, match="a folder"):
        load_pirnet(tmp_path)


def test_a_good_file_still_loads_identically(tmp_path, saved):
    back = load_pirnet(saved)
    p = np.tile([5.0, -3.0, 100.0, 0.0, 0.6, 0.8], (3, 1))
    ref = torch.load(saved, weights_only=True)
    assert back.config.features == 8 and back.norm == Normalization()
    for k, v in back.net.state_dict().items():
        assert torch.equal(v, ref["state_dict"][k]), k
    assert np.all(np.isfinite(back.corrected_field(p)))


def test_save_is_atomic(tmp_path, saved):
    path = tmp_path / "m.pt"
    path.write_bytes(saved.read_bytes())
    model = load_pirnet(saved)
    model.info = {"note": lambda: 0}  # torch.save fails while pickling, after it opened its output
    with pytest.raises(Exception, match="pickle"):
        model.save(path)
    assert path.read_bytes() == saved.read_bytes() and [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_bad_checkpoint_through_the_command_one_line(tmp_path, saved, capsys):
    path = _bad(tmp_path, saved, _nan_weight)
    rc = main(["build-lut", "--pirnet", str(path), "--out", str(tmp_path / "lut.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "holds NaN or infinite weights" in err[0], err
    obj = tmp_path / "obj.pt"
    torch.save({"x": _Gadget()}, obj)
    rc = main(["build-lut", "--pirnet", str(obj), "--out", str(tmp_path / "lut.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "weights_only" not in err[0], err
    assert not (tmp_path / "lut.npz").exists()
