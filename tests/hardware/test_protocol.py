"""The wire protocols (magrs.hardware.protocol): CRC, COBS, the packet codec, the stream decoders,
the fault -> counter mapping and the counts-to-uT rules."""

import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import magrs
from magrs.hardware.protocol import (
    STATUS_OVERFLOW,
    STATUS_READY,
    STATUS_SKIPPED,
    BinaryDecoder,
    Counters,
    PacketError,
    TextDecoder,
    cobs_decode,
    cobs_encode,
    counts_to_uT,
    crc16_ccitt_false,
    decode_packet,
    encode_packet,
    packet_payload,
    packet_size,
    range_for,
)

serial = pytest.importorskip("serial")


def crc_reference(data: bytes) -> int:
    """Bit-by-bit CRC-16/CCITT-FALSE, straight from its definition."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def test_crc_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc_reference(b"123456789") == 0x29B1


@given(st.binary(max_size=600))
def test_crc_matches_the_definition(data):
    assert crc16_ccitt_false(data) == crc_reference(data)


@given(st.binary(max_size=1200))
def test_cobs_round_trip(data):
    enc = cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(enc) == data


packets = st.integers(1, 40).flatmap(
    lambda n: st.tuples(
        st.integers(0, 2**32 - 1),
        st.integers(0, 2**32 - 1),
        st.floats(0.0625, 8.0, width=32),
        st.lists(st.integers(-32768, 32767), min_size=3 * n, max_size=3 * n),
        st.lists(st.integers(0, 255), min_size=n, max_size=n),
    )
)


@given(packets)
def test_packet_round_trip(p):
    seq, t_us, lsb, counts, status = p
    c = np.array(counts, dtype=np.int16).reshape(-1, 3)
    s = np.array(status, dtype=np.uint8)
    wire = encode_packet(seq, t_us, lsb, c, s)
    assert wire.endswith(b"\x00") and 0 not in wire[:-1]
    assert len(cobs_decode(wire[:-1])) == packet_size(c.shape[0])
    out = decode_packet(wire[:-1])
    assert (out.seq, out.t_us, out.lsb_uT) == (seq, t_us, lsb)
    assert out.counts.dtype == np.int16 and np.array_equal(out.counts, c)
    assert np.array_equal(out.status, s)
    # the same through the stream decoder, byte by byte
    dec = BinaryDecoder(Counters())
    got = [q for b in wire for q in dec.feed(bytes([b]))]
    assert len(got) == 1 and np.array_equal(got[0].counts, c)


@given(
    st.lists(st.tuples(st.binary(max_size=400), st.integers(0, 2**32 - 1)), min_size=1, max_size=8),
    st.integers(1, 64),
)
def test_valid_packets_survive_any_junk_between_them(items, chunk):
    """Packets separated by arbitrary junk (each junk run closed by a 0x00) all
    arrive, bit-exact and in order, however the stream is chunked."""
    rng = np.random.default_rng(len(items))
    stream = b""
    sent = []
    for junk, seq in items:
        c = rng.integers(-32768, 32768, size=(3, 3)).astype(np.int16)
        stream += junk + b"\x00" + encode_packet(seq, seq ^ 0xABCDEF, 0.5, c)
        sent.append((seq, c))
    dec = BinaryDecoder(Counters(), max_segment=256)
    got = []
    for i in range(0, len(stream), chunk):
        got += dec.feed(stream[i : i + chunk])
    assert [(p.seq, p.counts.tolist()) for p in got] == [(s, c.tolist()) for s, c in sent]


def test_runaway_stream_is_bounded_and_resynchronises():
    c = Counters()
    dec = BinaryDecoder(c, max_segment=2048)
    rng = np.random.default_rng(0)
    for _ in range(200):  # 1.6 MB without a delimiter
        assert dec.feed(rng.integers(1, 256, size=8192, dtype=np.uint8).tobytes()) == []
        assert dec.buffered <= 2048
    assert c.framing_errors + c.sync_discards == 1
    pk = dec.feed(b"\x00" + encode_packet(7, 1, 0.1, np.zeros((2, 3), np.int16)))
    assert [p.seq for p in pk] == [7]


def test_max_segment_set_after_construction_bounds_the_next_bytes():
    # the bound lives in the core's stream: an attribute set on the decoder was ignored
    c = Counters()
    dec = BinaryDecoder(c)
    assert dec.max_segment == 2048
    assert [p.seq for p in dec.feed(encode_packet(1, 1, 0.5, np.zeros((1, 3), np.int16)))] == [1]
    dec.max_segment = 64
    assert dec.feed(b"\x07" * 100) == [] and dec.buffered <= 64
    assert c.framing_errors == 1
    with pytest.raises(magrs.MagrsError, match="max_segment"):
        dec.max_segment = 10
    assert dec.max_segment == 64


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_decoder_mid_packet_pickles_and_copies_with_its_stream(how):
    # the stream state lives in the core (partial segment, runaway skip, sync leniency,
    # locked): a copy taken mid-packet finishes the packet, and is independent
    import copy
    import pickle

    from magrs.hardware.port import Acquisition

    wire = encode_packet(9, 1, 0.5, np.ones((2, 3), np.int16))
    dec = BinaryDecoder(Counters(), max_segment=300)
    assert dec.feed(b"\x01\x02\x00" + wire) and dec.feed(wire[:7]) == []
    clone = pickle.loads(pickle.dumps(dec)) if how == "pickle" else copy.deepcopy(dec)
    assert (clone.buffered, clone.max_segment, clone.locked) == (7, 300, True)
    assert [p.seq for p in clone.feed(wire[7:])] == [9] and dec.buffered == 7
    assert clone.feed(b"\x05\x00") == [] and clone.counters.framing_errors == 1  # not lenient any more
    assert [p.seq for p in dec.feed(wire[7:])] == [9] and dec.counters.framing_errors == 0
    acq = Acquisition("auto")
    acq.feed(wire[:5])
    twin = pickle.loads(pickle.dumps(acq)) if how == "pickle" else copy.deepcopy(acq)
    assert [f.seq for f in twin.feed(wire[5:])] == [9] and twin.protocol == "binary"


def test_binary_decoder_takes_bytes_like_data_only():
    dec = BinaryDecoder(Counters())
    wire = encode_packet(3, 1, 0.5, np.ones((2, 3), np.int16))
    for data in (wire, bytearray(wire), memoryview(wire)):
        assert [p.seq for p in dec.feed(data)] == [3]
    with pytest.raises(TypeError):
        dec.feed(5)  # type: ignore[arg-type]  # bytes(5) would be five 0x00 delimiters
    assert dec.counters.as_dict() == Counters().as_dict()


def test_feed_converted_takes_a_range_of_any_real_type():
    # an int is a float to a type checker (and to convert_counts): the core refused it
    dec = BinaryDecoder(Counters())
    wire = encode_packet(3, 1, 0.125, np.full((2, 3), 3000, np.int16))
    for r in (200, np.float32(200.0), np.int64(200), np.array(200.0), 200.0):
        ((_p, (b, sat, _sk, _nr, n_sat)),) = dec.feed_converted(wire, 0.0, r)  # type: ignore[arg-type]
        assert b.tolist() == [[200.0] * 3] * 2 and sat.all() and n_sat == 2, type(r)
    with pytest.raises(TypeError, match="range_uT"):
        dec.feed_converted(wire, 0.0, np.ones(3))


def _reframe(payload: bytes, fix_crc: bool = True) -> bytes:
    if fix_crc:
        payload = payload[:-2] + struct.pack("<H", crc16_ccitt_false(payload[:-2]))
    return cobs_encode(payload) + b"\x00"


def test_each_bad_packet_kind_is_dropped_and_counted():
    good = packet_payload(1, 0, 0.1, np.ones((4, 3), np.int16))
    cases = {
        "bad magic": (_reframe(b"MX" + good[2:]), "framing_errors"),
        "unknown version": (_reframe(good[:2] + b"\x02" + good[3:]), "framing_errors"),
        "wrong length": (_reframe(good[:3] + b"\x05" + good[4:]), "framing_errors"),
        "short": (_reframe(good[:10], fix_crc=False), "framing_errors"),
        "bad cobs": (b"\x09\x01\x02\x00", "framing_errors"),
        "bad crc": (_reframe(good[:-1] + bytes([good[-1] ^ 1]), fix_crc=False), "crc_failures"),
    }
    for name, (wire, counter) in cases.items():
        c = Counters()
        dec = BinaryDecoder(c)
        dec.feed(encode_packet(0, 0, 0.1, np.ones((4, 3), np.int16)))  # past the lenient first segment
        assert dec.feed(wire) == [], name
        assert getattr(c, counter) == 1, name
        assert c.crc_failures + c.framing_errors == 1, name
        assert c.sync_discards == 0


@pytest.mark.parametrize("n", [1, 25, 40])
def test_emulator_fault_kinds_map_to_one_counter_exhaustively(n):
    """Every possible drop position and truncation length is one framing
    error, every bit flip past byte 4 one CRC failure (the fault mapping)."""
    rig = magrs.Rig.grid(1, n, 10.0)
    counts = np.random.default_rng(n).integers(-24000, 24000, size=(n, 3)).astype(np.int16)
    counts[0, 0] = 0  # zeros inside, so COBS has several blocks
    payload = packet_payload(3, 4, rig.sensor.lsb_uT, counts)
    enc = cobs_encode(payload)
    k = 1 + len(payload) // 254
    for j in range(5, len(enc) - k + 1):
        with pytest.raises(PacketError) as e:
            decode_packet(enc[:j] + enc[j + k :])
        assert e.value.kind == "framing"
    for m in range(1, len(payload) + 1):
        with pytest.raises(PacketError) as e:
            decode_packet(enc[:m])
        assert e.value.kind == "framing"
    for i in range(4, len(payload)):
        for bit in (0, 3, 7):
            buf = bytearray(payload)
            buf[i] ^= 1 << bit
            with pytest.raises(PacketError) as e:
                decode_packet(cobs_encode(bytes(buf)))
            assert e.value.kind == "crc"


def test_counts_to_uT_saturation_and_skips():
    counts = np.array([[100, -200, 300], [24000, 5, -24000], [1, 2, 3], [32767, 0, 0], [7, 8, 9]], np.int16)
    status = np.array([1, 1 | STATUS_OVERFLOW, 1 | STATUS_OVERFLOW, 1, STATUS_SKIPPED], np.uint8)
    b, sat = counts_to_uT(counts, status, 1 / 30, 800.0)
    assert np.allclose(b[0], [100 / 30, -200 / 30, 10.0]) and not sat[0].any()
    assert sat[1].tolist() == [True, False, True] and b[1].tolist() == [800.0, 5 / 30, -800.0]
    assert sat[2].all() and b[2].tolist() == [800.0, 800.0, 800.0]  # flagged, no axis at range: all three
    assert sat[3].tolist() == [True, False, False] and b[3, 0] == 800.0
    assert np.isnan(b[4]).all() and not sat[4].any()
    rec = magrs.Recording(rig=magrs.Rig.grid(1, 5, 10.0), t=np.zeros(1), B=b[None])
    assert rec.saturated[0].tolist() == sat.tolist()  # FORMAT.md: readings at +-range are saturated


def _xor(body: bytes) -> bytes:
    x = 0
    for b in body:
        x ^= b
    return body + b"*%02X\r\n" % x


def test_text_protocol_lines():
    c = Counters()
    dec = TextDecoder(c)
    data = (
        b"# a comment from setup()\n"
        b"# magrs text v1 n_sensors=2 lsb_uT=0.5 checksum=xor8\r\n"
        + _xor(b"7,1000,1,2,3,-4,-5,-6")
        + _xor(b"8,2000,,,,10,20,30")  # sensor 0 skipped
        + b"9,3000,1,2,3,4,5,6\r\n"  # checksum required: missing -> crc failure
        + _xor(b"10,4000,1,2,3")[:-5]
        + b"00\r\n"  # wrong checksum
        + _xor(b"11,5000,1,2,3")  # wrong field count -> framing
        + b"\xff\xfe garbage\n"
        + b"\n"
    )
    pk = dec.feed(data)
    assert [p.seq for p in pk] == [7, 8]
    assert pk[0].counts.tolist() == [[1, 2, 3], [-4, -5, -6]] and pk[0].lsb_uT == 0.5
    assert pk[1].status.tolist() == [STATUS_SKIPPED, STATUS_READY]
    assert (c.crc_failures, c.framing_errors) == (2, 2)
    # microtesla values and no header: the sensor count comes from the first line
    d2 = TextDecoder(Counters())
    d2.feed(b"# magrs text v1 n_sensors=1 units=uT\n")
    (p,) = d2.feed(b"1,2,0.5,-1.25,800\n")
    assert p.lsb_uT == 1.0 and p.counts.tolist() == [[0.5, -1.25, 800.0]]
    d3 = TextDecoder(Counters())
    assert d3.feed(b"1,2,3,4,5,6,7,8\n")[0].counts.shape == (2, 3)


def _reference_counts_to_uT(counts, status, lsb_uT, range_uT):
    """The rules of docs/serial.md in plain numpy (the pre-core implementation), the oracle."""
    b = counts.astype(np.float64) * lsb_uT
    level = np.asarray(range_uT, dtype=np.float64) * (1.0 - 1e-6)
    sat = np.abs(b) >= level
    if counts.dtype.kind in "iu":
        sat |= np.abs(counts.astype(np.int64)) >= 32767
    flagged = (status & 0x02) != 0
    sat[flagged & ~sat.any(axis=1)] = True
    b = np.where(sat, np.where(b < 0, -np.asarray(range_uT), range_uT), b)
    skipped = (status & 0x04) != 0
    b[skipped] = np.nan
    sat[skipped] = False
    return b, sat


@given(
    st.integers(1, 30),
    st.integers(0, 2**32 - 1),
    st.sampled_from([1 / 30, 0.15, 1.5, 25.0]),
    st.booleans(),
)
def test_counts_to_uT_follows_the_rules_on_random_packets(n, seed, lsb, per_axis):
    from magrs.hardware.protocol import convert_counts

    rng = np.random.default_rng(seed)
    counts = rng.integers(-32768, 32768, size=(n, 3)).astype(np.int16)
    counts[rng.random((n, 3)) < 0.2] = 32767  # clipped counts are common
    status = rng.choice(np.array([0, 1, 2, 3, 4, 5, 7], dtype=np.uint8), size=n)
    range_uT = rng.uniform(50.0, 5000.0, size=(n, 3)) if per_axis else 800.0
    b, sat = counts_to_uT(counts, status, lsb, range_uT)
    rb, rsat = _reference_counts_to_uT(counts, status, lsb, range_uT)
    np.testing.assert_array_equal(sat, rsat)
    np.testing.assert_array_equal(b, rb)  # NaN where skipped, on both sides
    _b, _s, skipped, not_ready, saturated = convert_counts(counts, status, lsb, range_uT)
    assert skipped == int(((status & 4) != 0).sum()) and not_ready == int(((status & 5) == 0).sum())
    assert saturated == int(rsat.any(axis=1).sum())


def test_stop_flag_is_an_event_whose_set_takes_no_lock():
    """StopFlag: set/clear/is_set/wait as threading.Event's; ``set`` works while the event's lock is
    held (as it is when a second signal lands inside the first handler's ``Event.set``), where
    ``threading.Event.set`` would block for ever."""
    import threading
    import time

    from magrs.hardware.protocol import StopFlag

    f = StopFlag()
    assert isinstance(f, threading.Event) and not f.is_set()
    t0 = time.perf_counter()
    assert f.wait(0.05) is False and time.perf_counter() - t0 >= 0.045
    with f._cond:  # the lock threading.Event.set would take
        f.set()
    assert f.is_set() and f.wait(0.0) is True and f.wait() is True
    f.clear()
    assert not f.is_set()
    threading.Timer(0.05, f.set).start()  # set from another thread wakes a waiter
    assert f.wait(5.0) is True
    plain = threading.Event()
    with plain._cond:
        t = threading.Thread(target=plain.set, daemon=True)
        t.start()
        t.join(0.2)
        assert t.is_alive()  # the stock Event blocks on its held lock: what StopFlag avoids
    t.join(1.0)


def test_counts_to_uT_and_sleep_reject_bad_values_by_name():
    import threading

    from magrs.hardware.protocol import counts_to_uT, sleep_unless_stopped

    ok = counts_to_uT(np.array([[3, -3, 0]]), [1], 0.5, 800.0)[0]
    np.testing.assert_array_equal(ok, [[1.5, -1.5, 0.0]])  # integer counts and status as lists
    for counts, status, lsb, name in [
        (np.zeros((2, 3)), [300, 1], 0.1, "status"),
        (np.zeros((1, 3)), [-1], 0.1, "status"),
        (np.zeros((1, 3)), [1.5], 0.1, "status"),
        (np.array([["a", "b", "c"]]), [1], 0.1, "counts"),
        (np.zeros((1, 3)), [1], "x", "lsb_uT"),
        (np.zeros((1, 3)), [1], float("nan"), "lsb_uT"),
        (np.zeros((1, 3)), [1], -1.0, "lsb_uT"),
        (np.zeros((1, 3)), [1], 0.0, "lsb_uT"),
        (np.zeros((2, 3)), 0, 0.1, "status"),
        (np.zeros((2, 3)), np.zeros((2, 1), np.uint8), 0.1, "status"),
        (np.zeros((2, 3)), [], 0.1, "status"),
    ]:
        with pytest.raises(magrs.MagrsError, match=name):
            counts_to_uT(counts, status, lsb, 800.0)
    stop = threading.Event()
    assert sleep_unless_stopped(stop, float("nan")) is False and sleep_unless_stopped(stop, -1.0) is False
    stop.set()
    assert sleep_unless_stopped(stop, float("nan")) is True


def test_the_cores_conversion_refuses_a_range_of_another_layout():
    """Per-axis ranges are (n, 3): a (3, n) array of as many values is refused, not read row by row."""
    from magrs import _core

    counts = np.zeros((4, 3), dtype=np.int16)
    status = np.ones(4, dtype=np.uint8)
    b, *_ = _core.counts_to_uT(counts, status, 0.1, np.full((4, 3), 500.0), integer=True)
    assert b.shape == (4, 3)
    with pytest.raises(magrs.MagrsError, match="range_uT a float or"):
        _core.counts_to_uT(counts, status, 0.1, np.full((3, 4), 500.0), integer=True)
    b, *_ = _core.counts_to_uT(counts, status, 0.1, 500.0, integer=True)  # one range for all
    assert b.shape == (4, 3)


@given(
    st.lists(st.tuples(st.integers(1, 12), st.integers(0, 2**32 - 1), st.integers(0, 3)), min_size=1, max_size=6),
    st.integers(1, 97),
    st.booleans(),
)
def test_the_one_call_stream_path_equals_segment_decoding_and_the_reference_conversion(items, chunk, per_axis):
    """Acquisition's binary path (the core decodes and converts a whole read in one call) gives
    the packets, readings and counters of decoding each segment alone and converting with the
    independent reference, however the stream is chunked, with corrupt and foreign packets between."""
    from magrs.hardware.port import Acquisition

    rng = np.random.default_rng(len(items) * 7 + chunk)
    n_stream = next((n for n, _s, f in items if f != 1), 1)  # the first frame decides the sensor count
    range_uT = rng.uniform(50.0, 3000.0, size=(n_stream, 3)) if per_axis else 800.0
    stream, want = b"", []
    for n, seed, fault in items:
        r = np.random.default_rng(seed)
        counts = r.integers(-32768, 32768, size=(n, 3)).astype(np.int16)
        counts[r.random((n, 3)) < 0.2] = 32767
        status = r.choice(np.array([0, 1, 2, 3, 4, 5, 7], dtype=np.uint8), size=n)
        payload = packet_payload(seed, seed ^ 0x5A5A, 0.15, counts, status)
        if fault == 1:  # a wrong CRC: one failure, no frame
            payload = payload[:-1] + bytes([payload[-1] ^ 0x10])
        stream += cobs_encode(payload) + b"\x00"
        if fault != 1 and n == n_stream:
            rb, rsat = _reference_counts_to_uT(counts, status, float(np.float32(0.15)), range_for(range_uT, (n, 3)))
            want.append((seed, counts, rb, rsat))
    acq = Acquisition("binary", range_uT=range_uT)
    got = [f for i in range(0, len(stream), chunk) for f in acq.feed(stream[i : i + chunk])]
    assert [f.seq for f in got] == [w[0] for w in want]
    for f, (_seq, counts, rb, rsat) in zip(got, want):
        np.testing.assert_array_equal(f.packet.counts, counts)
        np.testing.assert_array_equal(f.saturated, rsat)
        np.testing.assert_array_equal(f.B, rb)
    # the same counters as decoding each segment on its own
    ref = Counters()
    for seg in stream.split(b"\x00")[:-1]:
        try:
            decode_packet(seg)
        except PacketError as e:
            ref.crc_failures += e.kind == "crc"
            ref.framing_errors += e.kind == "framing"
    c = acq.counters
    assert c.crc_failures + c.framing_errors + c.sync_discards == ref.crc_failures + ref.framing_errors
    assert c.frames == len(want) and c.sensor_mismatch == sum(1 for n, _s, f in items if f != 1 and n != n_stream)
