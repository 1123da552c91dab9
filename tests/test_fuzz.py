"""Fuzz suite (issue 13): malformed recordings, model.json, rig TOML, lookup tables (.npz), PIRNet
checkpoints (.pt) and serial byte streams give a MagrsError (a ValueError) or a valid result,
never another exception, and never change the input; valid inputs round-trip exactly.

Example counts are modest here (``MAGRS_FUZZ_EXAMPLES``, default 25 per test, the whole file
in well under a minute); ``benchmarks/fuzz.py`` runs >= 2,000 per file type.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import tempfile
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import magrs
from magrs.cli.main import main
from magrs.errors import MagrsError
from magrs.hardware.port import Acquisition
from magrs.hardware.protocol import encode_packet
from magrs.physics.effects import model_spec
from magrs.physics.model import CalibratedModel

N_EXAMPLES = int(os.environ.get("MAGRS_FUZZ_EXAMPLES", "25"))
FUZZ = settings(max_examples=N_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))
COUNTS: dict[str, int] = {}
"""Inputs tried per file type (read by benchmarks/fuzz.py)."""

RIG = magrs.Rig.grid(2, 3, 20.0)
WORK = Path(tempfile.mkdtemp(prefix="magrs-fuzz-"))

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_subnormal=False)
any_float = st.floats(allow_subnormal=False, width=64)


def _count(kind: str) -> None:
    COUNTS[kind] = COUNTS.get(kind, 0) + 1


# --------------------------------------------------------------- values
def _json_values():
    scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), any_float, st.text(max_size=8))
    return st.recursive(
        scalars,
        lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=3),
        max_leaves=12,
    )


_DTYPES = st.sampled_from(["f8", "f4", "i2", "i8", "u1", "c16", "b1", "S3"])
_arrays = _DTYPES.flatmap(
    lambda dt: hnp.arrays(
        np.dtype(dt),
        hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=8),
        elements={"allow_subnormal": False} if dt[0] in "fc" else None,
    )
)
_attr_values = st.one_of(
    any_float,
    st.integers(-(2**63), 2**63 - 1),
    st.text(max_size=10),
    st.binary(max_size=10).map(np.bytes_),
    _arrays,
)


# ----------------------------------------------------------- recordings
def _base_recording() -> Path:
    path = WORK / "base.h5"
    if not path.exists():
        n = 20
        pose = np.tile([0.0, 0.0, 100.0, 0.0, 0.0, 1.0], (n, 1))
        b = magrs.simulate(RIG, pose)
        b[3, 1] = np.nan
        rec = magrs.Recording(
            rig=RIG,
            t=np.arange(n) / 100.0,
            B=b,
            pose=pose,
            config=np.arange(n) // 4,
            background=np.zeros((2, 6, 3)),
            orientation=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
            calibration=magrs.io.Calibration(np.zeros((6, 3)), np.tile(np.eye(3), (6, 1, 1))),
        )
        magrs.write_recording(path, rec)
    return path


_ITEMS = [
    "frames/t",
    "frames/B",
    "frames/pose",
    "frames/config",
    "frames/orientation",
    "background/B",
    "array/positions",
    "array/noise_uT",
    "array/orientations",
    "frames",
    "array",
    "magnet",
    "calibration",
]
_NODES = ["/", "array", "magnet", "workspace", "calibration", "frames"]
_KEYS = [
    "format",
    "version",
    "source",
    "description",
    "rig_name",
    "sensor_model",
    "range_uT",
    "lsb_uT",
    "noise_uT",
    "grid_shape",
    "shape",
    "inner_radius_mm",
    "outer_radius_mm",
    "length_mm",
    "remanence_T",
    "moment_Am2",
    "min_mm",
    "max_mm",
    "offset_uT",
    "matrix",
]
_edit = st.one_of(
    st.tuples(st.just("replace"), st.sampled_from(_ITEMS), _arrays),
    st.tuples(st.just("attr"), st.sampled_from(_NODES), st.sampled_from(_KEYS), _attr_values),
    st.tuples(st.just("delete"), st.sampled_from(_ITEMS + [f"@{k}" for k in _KEYS])),
    st.tuples(st.just("group"), st.sampled_from(_ITEMS)),
    st.tuples(st.just("resize"), st.sampled_from(["frames/t", "frames/B"]), st.integers(0, 10**7)),
)
_damage = st.one_of(
    st.none(),
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0, allow_subnormal=False)),
    st.tuples(
        st.just("bytes"),
        st.lists(st.tuples(st.floats(0.0, 1.0, allow_subnormal=False), st.binary(min_size=1, max_size=16)), max_size=4),
    ),
)


def _apply(f: h5py.File, edit: tuple) -> None:
    kind = edit[0]
    if kind == "replace":
        if edit[1] in f:
            del f[edit[1]]
        f[edit[1]] = edit[2]
    elif kind == "attr":
        if edit[1] in f:
            f[edit[1]].attrs[edit[2]] = edit[3]
    elif kind == "delete":
        name = edit[1]
        if name.startswith("@"):
            f.attrs.pop(name[1:], None)
        elif name in f:
            del f[name]
    elif kind == "group":
        if edit[1] in f:
            del f[edit[1]]
        f.create_group(edit[1])
    elif kind == "resize" and isinstance(f.get(edit[1]), h5py.Dataset) and f[edit[1]].maxshape[:1] == (None,):
        f[edit[1]].resize(edit[2], axis=0)


def _mutated_recording(edits, damage) -> Path:
    path = WORK / "fuzz.h5"
    path.write_bytes(_base_recording().read_bytes())
    with h5py.File(path, "a") as f:
        for e in edits:
            try:
                _apply(f, e)
            except (TypeError, ValueError, KeyError, IndexError, OSError):
                pass  # h5py cannot store that: the file keeps what it had
    raw = bytearray(path.read_bytes())
    if damage and damage[0] == "truncate":
        raw = raw[: int(len(raw) * damage[1])]
    elif damage:
        for where, data in damage[1]:
            i = int(where * max(len(raw) - len(data), 0))
            raw[i : i + len(data)] = data
    path.write_bytes(bytes(raw))
    return path


def _read_safely(read, path: Path):
    """``read(path)``: a result or a MagrsError; any other exception fails; the file is left as it was."""
    before = path.read_bytes()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", magrs.io.RecoveryWarning)
            out = read(path)
    except MagrsError as e:
        assert str(e), "an empty message"
        out = e
    assert path.read_bytes() == before, "reading changed the input"
    return out


@FUZZ
@given(st.lists(_edit, min_size=1, max_size=4), _damage)
def test_malformed_recordings_give_a_format_error_or_a_recording(edits, damage):
    _count("recording")
    got = _read_safely(magrs.read_recording, _mutated_recording(edits, damage))
    if isinstance(got, magrs.Recording):
        assert got.B.shape == (got.n_frames, got.rig.n_sensors, 3) and np.all(np.isfinite(got.t))
        assert not np.isinf(got.B).any()


@settings(max_examples=max(5, N_EXAMPLES // 3), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(_edit, min_size=1, max_size=3), _damage)
def test_malformed_recordings_through_the_command_one_line(edits, damage):
    _count("recording_cli")
    path = _mutated_recording(edits, damage)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["rig", "--from", str(path)])  # reads the whole recording, as every command does
    assert rc in (0, 2), err.getvalue()
    if rc == 2:
        lines = err.getvalue().strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("magrs rig: error: "), lines


def test_poses_files_malformed_give_a_format_error():
    path = WORK / "poses-base.h5"
    magrs.write_poses(path, np.zeros((4, 6)), np.ones(4), np.ones(4, bool), covariance=np.zeros((4, 6, 6)))

    @FUZZ
    @given(
        st.lists(
            st.tuples(
                st.just("replace"),
                st.sampled_from(
                    [
                        "estimates/pose",
                        "estimates/residual_uT",
                        "estimates/converged",
                        "estimates/covariance",
                        "estimates/present",
                        "estimates/fit_ok",
                        "estimates/strength",
                    ]
                ),
                _arrays,
            ),
            min_size=1,
            max_size=3,
        )
    )
    def run(edits):
        _count("poses")
        p = WORK / "poses-fuzz.h5"
        p.write_bytes(path.read_bytes())
        with h5py.File(p, "a") as f:
            for e in edits:
                with contextlib.suppress(TypeError, ValueError, KeyError, IndexError, OSError):
                    _apply(f, e)
        _read_safely(magrs.read_poses, p)

    run()


# ----------------------------------------------------------- model.json
def _model_doc() -> dict:
    return CalibratedModel(rig=RIG, spec=model_spec(RIG), noise_uT=np.full((6, 3), 0.3)).to_dict()


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            yield from _paths(v, (*prefix, i))


_MODEL_PATHS = [p for p in _paths(_model_doc()) if p]


def _set_path(doc, path, value):
    node = doc
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value


_DELETE = object()


@FUZZ
@given(
    st.lists(st.tuples(st.sampled_from(_MODEL_PATHS), st.one_of(st.just(_DELETE), _json_values())), max_size=4),
    st.one_of(st.none(), st.binary(max_size=64)),
)
def test_malformed_model_json_gives_a_magrs_error(edits, raw):
    _count("model.json")
    path = WORK / "model.json"
    if raw is not None:
        path.write_bytes(raw)
    else:
        doc = _model_doc()
        for p, v in edits:
            with contextlib.suppress(KeyError, IndexError, TypeError):
                _set_path(doc, p, v if v is _DELETE else copy.deepcopy(v))
        path.write_text(json.dumps(doc))
    got = _read_safely(CalibratedModel.load, path)
    if isinstance(got, CalibratedModel):
        assert got.noise_uT.shape == (6, 3) and np.all(got.noise_uT > 0)


# ------------------------------------------------------------- rig TOML
_RIG_PATHS = [p for p in _paths(RIG.to_dict()) if p]


@FUZZ
@given(
    st.lists(st.tuples(st.sampled_from(_RIG_PATHS), st.one_of(st.just(_DELETE), _json_values())), max_size=4),
    st.one_of(st.none(), st.text(max_size=60), st.binary(max_size=40)),
)
def test_malformed_rig_toml_gives_a_magrs_error(edits, raw):
    _count("rig.toml")
    path = WORK / "rig.toml"
    if isinstance(raw, bytes):
        path.write_bytes(raw)
    elif isinstance(raw, str):
        path.write_text(raw, encoding="utf-8", errors="surrogatepass") if raw.isprintable() else path.write_bytes(
            raw.encode("utf-8", "replace")
        )
    else:
        doc = RIG.to_dict()
        for p, v in edits:
            with contextlib.suppress(KeyError, IndexError, TypeError):
                _set_path(doc, p, v if v is _DELETE else copy.deepcopy(v))
        try:
            text = tomli_w.dumps(doc)
        except (TypeError, ValueError):
            assume(False)  # TOML cannot hold it (None, mixed arrays)
        path.write_text(text)
    _read_safely(magrs.Rig.load, path)


# --------------------------------------------------------- byte streams
_packet = st.tuples(
    st.sampled_from([6, 6, 6, 1, 5, 7, 255]),
    st.sampled_from([0.05, 0.05, 0.05, 0.0, -0.05, float("nan"), float("inf"), 1e-30, 3e38]),
    st.integers(0, 2**32 - 1),
    st.integers(-32768, 32767),
)
_chunk = st.one_of(
    _packet.map(lambda p: encode_packet(p[2], p[2] * 250, p[1], np.full((p[0], 3), p[3], np.int16))),
    st.binary(max_size=40),
    st.just(b"\x00"),
    st.sampled_from(
        [
            b"# magrs text v1 n_sensors=6 lsb_uT=0.05\n",
            b"# magrs text v1 n_sensors=2\n",
            b"1,2," + b",".join([b"1"] * 18) + b"\n",
            b"3,4," + str(2**63).encode() + b",1\n",
            b"# magrs text v1 units=uT\n",
            b"5,6," + b",".join([b"1e400"] * 18) + b"\n",
        ]
    ),
)


@FUZZ
@given(
    st.lists(_chunk, max_size=30),
    st.lists(st.integers(1, 200), max_size=10),
    st.sampled_from(["binary", "text", "auto"]),
    st.booleans(),
)
def test_byte_streams_never_raise_and_every_frame_fits(chunks, cuts, protocol, with_rig):
    _count("stream")
    data = b"".join(chunks)
    acq = Acquisition(protocol, n_sensors=6 if with_rig else None, range_uT=RIG.sensor.range_uT)
    frames, i = [], 0
    for c in [*cuts, len(data)]:
        frames += acq.feed(data[i : i + c])
        i += c
    frames += acq.feed(data[i:])
    want = 6 if with_rig else (frames[0].B.shape[0] if frames else None)
    for f in frames:
        assert f.B.shape == (want, 3) and f.packet.lsb_uT > 0 and np.isfinite(f.packet.lsb_uT)
        assert not np.isinf(f.B).any()
    c = acq.counters
    assert c.frames == len(frames)


# ------------------------------------------------------ lookup tables
_LUT_ITEMS = [
    "format",
    "version",
    "x_mm",
    "y_mm",
    "z_mm",
    "orientations",
    "dpos_mm",
    "rotvec_rad",
    "estimates",
    "rig",
    "model",
    "k_orient",
    "max_angle_rad",
    "background_uT",
    "base_model",
]
_lut_values = st.one_of(
    _arrays,
    _attr_values.map(np.asarray),
    _json_values().map(lambda v: np.array(json.dumps(v))),
    st.just(np.array([1.0, "a"], dtype=object)),  # pickled on writing, refused on reading
)
_lut_edit = st.one_of(
    st.tuples(st.just("replace"), st.sampled_from(_LUT_ITEMS), _lut_values),
    st.tuples(st.just("delete"), st.sampled_from(_LUT_ITEMS)),
    st.tuples(st.just("rig"), st.sampled_from(_RIG_PATHS), st.one_of(st.just(_DELETE), _json_values())),
)


def _base_lut() -> dict[str, np.ndarray]:
    path = WORK / "base-lut.npz"
    if not path.exists():
        from magrs.physics.datasets import fibonacci_sphere
        from magrs.solve.lut import LookupTable

        ori = fibonacci_sphere(3)
        xs, ys, zs = np.array([-10.0, 10.0]), np.array([-5.0, 5.0]), np.array([50.0, 90.0])
        d = np.full((2, 2, 2, 3, 3), 0.5)
        LookupTable(xs, ys, zs, ori, d, d * 0.01, RIG, background_uT=np.ones((6, 3)), model="fuzz").save(path)
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _damaged(path: Path, damage) -> None:
    raw = bytearray(path.read_bytes())
    if damage and damage[0] == "truncate":
        raw = raw[: int(len(raw) * damage[1])]
    elif damage:
        for where, data in damage[1]:
            i = int(where * max(len(raw) - len(data), 0))
            raw[i : i + len(data)] = data
    path.write_bytes(bytes(raw))


@FUZZ
@given(st.lists(_lut_edit, max_size=4), _damage, st.booleans())
def test_malformed_lookup_tables_give_a_format_error_or_a_table(edits, damage, as_npy):
    from magrs.solve.lut import LookupTable

    _count("lut")
    items = _base_lut()
    for e in edits:
        if e[0] == "replace":
            items[e[1]] = e[2]
        elif e[0] == "delete":
            items.pop(e[1], None)
        else:
            doc = RIG.to_dict()
            with contextlib.suppress(KeyError, IndexError, TypeError):
                _set_path(doc, e[1], e[2] if e[2] is _DELETE else copy.deepcopy(e[2]))
            items["rig"] = np.array(json.dumps(doc))
    path = WORK / ("fuzz-lut.npy" if as_npy else "fuzz-lut.npz")
    with open(path, "wb") as f:
        if as_npy:
            np.save(f, items.get("dpos_mm", np.zeros(3)), allow_pickle=True)
        else:
            np.savez(f, **items)
    _damaged(path, damage)
    got = _read_safely(LookupTable.load, path)
    if isinstance(got, MagrsError):
        assert "\n" not in str(got) and str(path) in str(got), str(got)
    else:
        assert got.dpos_mm.shape == (*got.shape, 3) and np.isfinite(got.dpos_mm).all()
        got.apply(np.array([0.0, 0.0, 70.0, 0.0, 0.0, 1.0]))


# ------------------------------------------------------ PIRNet checkpoints
def _base_checkpoint() -> Path:
    path = WORK / "base.pt"
    if not path.exists():
        from magrs.learn.pirnet import Normalization, PIRNet, PIRNetConfig

        PIRNet(PIRNetConfig(rows=2, cols=3, features=4, blocks=1, hidden=8), RIG, Normalization()).save(path)
    return path


def _checkpoint_paths() -> list[tuple]:
    torch = pytest.importorskip("torch")
    d = torch.load(_base_checkpoint(), weights_only=True)
    plain = {k: v for k, v in d.items() if k != "state_dict"}
    return [p for p in _paths(plain) if p] + [("state_dict", k) for k in d["state_dict"]] + [("state_dict",)]


def _tensors():
    torch = pytest.importorskip("torch")
    return _arrays.filter(lambda a: a.dtype.kind in "fiub").map(lambda a: torch.from_numpy(np.array(a)))


@FUZZ
@given(st.data(), _damage)
def test_malformed_checkpoints_give_a_format_error_or_a_model(data, damage):
    torch = pytest.importorskip("torch")
    from magrs.learn.pirnet import PIRNet, load_pirnet

    _count("checkpoint")
    d = torch.load(_base_checkpoint(), weights_only=True)
    paths = _checkpoint_paths()
    values = st.one_of(st.just(_DELETE), _json_values(), _tensors())
    for p, v in data.draw(st.lists(st.tuples(st.sampled_from(paths), values), max_size=4)):
        with contextlib.suppress(KeyError, IndexError, TypeError, ValueError, RuntimeError), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a path into a tensor put there by an earlier edit: torch may refuse
            _set_path(d, p, v)
    if data.draw(st.booleans()):
        d = data.draw(_json_values())  # not a dict at all
    path = WORK / "fuzz.pt"
    torch.save(d, path)
    _damaged(path, damage)
    got = _read_safely(load_pirnet, path)
    if isinstance(got, MagrsError):
        msg = str(got)
        assert "\n" not in msg and "weights_only" not in msg and str(path) in msg, msg
    else:
        assert isinstance(got, PIRNet)
        for k, t in got.net.state_dict().items():
            assert not t.is_floating_point() or bool(torch.isfinite(t).all()), k
        assert got.corrected_field(np.array([[0.0, 0.0, 70.0, 0.0, 0.0, 1.0]])).shape == (1, 6, 3)


# ------------------------------------------------------------ round trips
@st.composite
def _rigs(draw):
    n = draw(st.integers(2, 6))
    pos = draw(hnp.arrays(np.float64, (n, 3), elements=st.floats(-100, 100, allow_subnormal=False)))
    assume(np.ptp(pos, axis=0).max() > 1.0)
    return magrs.Rig(
        sensor_positions=pos, sensor=magrs.SensorModel(noise_uT=draw(st.floats(0.01, 5.0, allow_subnormal=False)))
    )


@st.composite
def _recordings(draw):
    rig = draw(_rigs())
    n, t = rig.n_sensors, draw(st.integers(0, 12))
    b = draw(hnp.arrays(np.float64, (t, n, 3), elements=st.floats(-800, 800, allow_subnormal=False) | st.just(np.nan)))
    times = np.cumsum(draw(hnp.arrays(np.float64, (t,), elements=st.floats(1e-4, 1.0, allow_subnormal=False))))
    pose = None
    if draw(st.booleans()):
        ax = draw(hnp.arrays(np.float64, (t, 3), elements=st.floats(0.1, 1.0, allow_subnormal=False)))
        pose = np.hstack(
            [draw(hnp.arrays(np.float64, (t, 3), elements=finite)), ax / np.linalg.norm(ax, axis=1)[:, None]]
        )
    config = draw(st.none() | hnp.arrays(np.int64, (t,), elements=st.integers(-5, 10**12)))
    bg = draw(st.none() | hnp.arrays(np.float64, (draw(st.integers(0, 3)), n, 3), elements=finite))
    return magrs.Recording(
        rig=rig,
        t=times,
        B=b,
        pose=pose,
        config=config,
        background=bg,
        source=draw(st.sampled_from(["simulated", "measured"])),
        description=draw(
            st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=20)
        ),
    )


@FUZZ
@given(_recordings())
def test_recordings_round_trip_exactly(rec):
    _count("round_trip")
    path = WORK / "rt.h5"
    magrs.write_recording(path, rec)
    back = magrs.read_recording(path)
    for name in ("t", "B", "pose", "config", "background"):
        a, b = getattr(rec, name), getattr(back, name)
        assert (a is None) == (b is None), name
        if a is not None:
            np.testing.assert_array_equal(b, a)
    assert back.rig == rec.rig and back.description == rec.description and back.unreadable_frames == 0


@FUZZ
@given(_rigs())
def test_rigs_and_models_round_trip_exactly(rig):
    _count("round_trip")
    path = WORK / "rt.toml"
    rig.save(path)
    assert magrs.Rig.load(path) == rig
    model = CalibratedModel(rig=rig, spec=model_spec(rig), noise_uT=np.full((rig.n_sensors, 3), 0.2))
    mpath = model.save(WORK / "rt.json")
    assert CalibratedModel.load(mpath) == model


@FUZZ
@given(
    st.integers(0, 10).flatmap(
        lambda t: st.tuples(
            hnp.arrays(np.float64, (t, 6), elements=finite | st.just(np.nan)),
            hnp.arrays(np.float64, (t,), elements=st.floats(0, 1e3, allow_subnormal=False)),
            hnp.arrays(np.bool_, (t,)),
        )
    )
)
def test_poses_round_trip_exactly(arrays):
    _count("round_trip")
    pose, res, conv = arrays
    path = WORK / "rt-poses.h5"
    magrs.write_poses(path, pose, res, conv, fit_ok=conv)
    back = magrs.read_poses(path)
    np.testing.assert_array_equal(back.pose, pose)
    np.testing.assert_array_equal(back.residual_uT, res)
    np.testing.assert_array_equal(back.converged, conv)
    np.testing.assert_array_equal(back.fit_ok, conv)


@pytest.fixture(scope="module", autouse=True)
def _clean_workdir():
    yield
    import shutil

    shutil.rmtree(WORK, ignore_errors=True)
