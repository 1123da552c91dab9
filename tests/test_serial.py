"""Serial acquisition: protocol, decoder, reader, recorder, tracker (magrs.serial).

Real pseudo-terminals (os.openpty) carry the bytes wherever a port is involved.
"""

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import tty

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import magrs
from magrs.hardware.emulator import Emulator, Faults
from magrs.hardware.serial import (
    STATUS_OVERFLOW,
    STATUS_READY,
    STATUS_SKIPPED,
    Acquisition,
    AutoDecoder,
    BinaryDecoder,
    ClockSync,
    Counters,
    SerialReader,
    TextDecoder,
    cobs_decode,
    cobs_encode,
    counts_to_uT,
    crc16_ccitt_false,
    decode_packet,
    encode_packet,
    packet_payload,
    packet_size,
    record,
    track,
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


@given(st.binary(max_size=3000), st.lists(st.integers(1, 300), max_size=20))
def test_arbitrary_bytes_never_raise_nor_yield_bad_packets(data, cuts):
    """Fuzz: whatever arrives, no exception, and every packet that comes out
    was literally on the wire with a valid CRC."""
    for proto in ("binary", "text", "auto"):
        acq = Acquisition(proto)
        frames = []
        i = 0
        for c in [*cuts, len(data)]:
            frames += acq.feed(data[i : i + c])
            i += c
        frames += acq.feed(data[i:])
        for f in frames:
            p = f.packet
            if proto == "binary" or acq.protocol == "binary":
                payload = packet_payload(p.seq, p.t_us, p.lsb_uT, p.counts, p.status)
                assert crc16_ccitt_false(payload[:-2]) == struct.unpack("<H", payload[-2:])[0]
                assert cobs_encode(payload) in data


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
        assert len(dec._buf) <= 2048
    assert c.framing_errors + c.sync_discards == 1
    pk = dec.feed(b"\x00" + encode_packet(7, 1, 0.1, np.zeros((2, 3), np.int16)))
    assert [p.seq for p in pk] == [7]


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


def test_first_partial_segment_is_a_sync_discard():
    wire = encode_packet(5, 0, 0.1, np.ones((4, 3), np.int16))
    acq = Acquisition("binary")
    frames = acq.feed(wire[40:] + wire + wire.replace(b"\x00", b"") + b"\x00")
    assert [f.seq for f in frames] == [5, 5]
    c = acq.counters
    assert (c.sync_discards, c.framing_errors, c.seq_resets) == (1, 0, 1)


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
        with pytest.raises(magrs.hardware.serial.PacketError) as e:
            decode_packet(enc[:j] + enc[j + k :])
        assert e.value.kind == "framing"
    for m in range(1, len(payload) + 1):
        with pytest.raises(magrs.hardware.serial.PacketError) as e:
            decode_packet(enc[:m])
        assert e.value.kind == "framing"
    for i in range(4, len(payload)):
        for bit in (0, 3, 7):
            buf = bytearray(payload)
            buf[i] ^= 1 << bit
            with pytest.raises(magrs.hardware.serial.PacketError) as e:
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


def test_sequence_gaps_wrap_and_resets():
    acq = Acquisition("binary")
    c0 = np.zeros((1, 3), np.int16)
    seqs = [2**32 - 2, 2**32 - 1, 0, 1, 5, 6, 2, 3]
    for s in seqs:
        acq.feed(encode_packet(s, 0, 1.0, c0))
    c = acq.counters
    assert (c.frames, c.lost_frames, c.sequence_gaps, c.seq_resets) == (8, 3, 1, 1)


def test_clock_unwraps_and_syncs_with_drift():
    rng = np.random.default_rng(1)
    acq = Acquisition("binary")
    c0 = np.zeros((1, 3), np.int16)
    t_true = np.arange(0, 30, 0.005)  # host seconds
    drift = 120e-6  # the MCU clock runs 120 ppm slow
    t_us = (2**32 - 3_000_000 + np.round(t_true * (1 - drift) * 1e6).astype(np.int64)) % 2**32
    delay = 200e-6 + rng.exponential(300e-6, size=t_true.size)
    frames = []
    for k, (tu, th, d) in enumerate(zip(t_us, t_true, delay)):
        frames += acq.feed(encode_packet(k, int(tu), 1.0, c0), t_arrival=1000.0 + th + d)
    t = np.array([f.t for f in frames])
    assert np.allclose(np.diff(t), 0.005 * (1 - drift), atol=2e-6)  # unwrapped through the 2^32 wrap
    assert t[0] == pytest.approx((2**32 - 3_000_000) * 1e-6)
    clk = acq.clock
    assert clk.drift_ppm == pytest.approx(120.0, abs=10.0)
    # the estimated host time of the sample: true time plus the minimum transport delay (200 us)
    wall = 1000.0 + acq._wall_minus_perf + t_true[-1] + 200e-6
    assert abs(frames[-1].t_host - wall) < 50e-6


def test_clock_sync_tracks_a_linear_relation():
    cs = ClockSync(window_s=0.5)
    for k in range(2000):
        t = k * 0.01
        cs.update(t, 50.0 + t * (1 + 30e-6) + 1e-4 * (k % 7))
    assert cs.drift_ppm == pytest.approx(30.0, abs=1.0)
    assert cs.host_time(20.0) == pytest.approx(50.0 + 20.0 * (1 + 30e-6), abs=1e-5)


# -------------------------------------------------------------- text protocol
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


def test_auto_detects_either_protocol():
    rig = magrs.Rig.default()
    for proto in ("binary", "text"):
        emu = Emulator(rig, protocol=proto, seed=3)
        acq = Acquisition("auto")
        frames = [f for _, b in emu.packets(50) for f in acq.feed(b)]
        assert acq.protocol == proto and len(frames) == 50
        assert isinstance(acq.decoder, AutoDecoder)
        assert acq.counters.crc_failures + acq.counters.framing_errors + acq.counters.sync_discards == 0


# ----------------------------------------------------------- emulator mapping
@pytest.mark.parametrize("protocol", ["binary", "text"])
def test_emulated_faults_match_the_counters_exactly(protocol):
    rig = magrs.Rig.default()
    rig.sensor.range_uT = 150.0  # the random walk then saturates some sensors
    faults = Faults(bit_flips=0.04, drop_bytes=0.04, truncate=0.04, garbage=0.05, seq_jump=0.02, seed=11)
    emu = Emulator(
        rig,
        trajectory="random-walk",
        protocol=protocol,
        faults=faults,
        skip=0.01,
        seed=5,
        seq_start=2**32 - 300,
        t_start_us=2**32 - 500_000,
    )
    acq = Acquisition(protocol, range_uT=150.0)
    frames = [f for _, b in emu.packets(1500) for f in acq.feed(b)]
    rep = emu.report
    assert min(rep.bit_flips, rep.drop_bytes, rep.truncated, rep.garbage_bursts, rep.seq_jumps) > 5
    got = acq.counters.as_dict()
    assert {k: got[k] for k in rep.expected_counters()} == rep.expected_counters()
    assert [f.seq for f in frames] == rep.intact_seqs
    assert rep.saturated > 100 and rep.skipped > 100


# ------------------------------------------------------------ pseudo-terminals
def _pty():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def _writer(fd):
    def write(data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]

    return write


@pytest.mark.parametrize("protocol", ["binary", "text"])
def test_pty_frames_bit_exact_in_order_and_counters_exact(protocol):
    rig = magrs.Rig.default()
    rig.sensor.range_uT = 200.0
    master, slave, name = _pty()
    emitted = []
    faults = Faults(bit_flips=0.03, drop_bytes=0.03, truncate=0.03, garbage=0.03, seq_jump=0.02, seed=2)
    emu = Emulator(rig, trajectory="random-walk", protocol=protocol, faults=faults, skip=0.005, seed=9, rate_hz=2000)
    n = 1500
    with SerialReader(name, protocol=protocol, rig=rig) as rd:
        th = threading.Thread(
            target=emu.stream,
            args=(_writer(master),),
            kwargs={"frames": n, "realtime": False, "on_frame": lambda f, ok: emitted.append((f, ok))},
        )
        th.start()
        got = []
        t_end = time.monotonic() + 30
        while len(got) < emu.report.intact or th.is_alive():
            got += rd.read()
            assert time.monotonic() < t_end
        th.join()
    os.close(master)
    os.close(slave)
    intact = [f for f, ok in emitted if ok]
    assert len(got) == len(intact) == emu.report.intact
    for fr, ef in zip(got, intact):
        p = fr.packet
        assert (p.seq, p.t_us) == (ef.seq, ef.t_us)
        assert np.array_equal(p.status & 0x07, ef.status) or protocol == "text"
        skipped = (ef.status & STATUS_SKIPPED) != 0
        assert np.array_equal(np.asarray(p.counts)[~skipped], ef.counts[~skipped])
        b, _ = counts_to_uT(ef.counts, ef.status, p.lsb_uT, 200.0)
        assert np.array_equal(fr.B, b, equal_nan=True)
    got_c = rd.counters.as_dict()
    exp = emu.report.expected_counters()
    assert {k: got_c[k] for k in exp} == exp


def test_loop_and_socket_urls():
    rig = magrs.Rig.default()
    emu = Emulator(rig, seed=1)
    wire = b"".join(b for _, b in emu.packets(30))
    port = serial.serial_for_url("loop://", timeout=0.05)
    th = threading.Thread(target=port.write, args=(wire,))  # the loop holds 4 kB: write while reading
    th.start()
    with SerialReader(port) as rd:
        frames = []
        while len(frames) < 30:
            frames += rd.read()
    th.join()
    assert [f.seq for f in frames] == list(range(30)) and rd.protocol == "binary"
    # socket://: the device side is a TCP server here
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def serve():
        conn, _ = srv.accept()
        time.sleep(0.2)  # pyserial discards what is there when it opens (reset_input_buffer)
        conn.sendall(wire)
        time.sleep(0.5)
        conn.close()

    th = threading.Thread(target=serve)
    th.start()
    with SerialReader(f"socket://127.0.0.1:{srv.getsockname()[1]}", protocol="binary") as rd:
        frames = []
        while len(frames) < 30:
            frames += rd.read()
    th.join()
    srv.close()
    assert [f.seq for f in frames] == list(range(30))


def test_record_survives_port_loss_with_a_valid_file(tmp_path):
    rig = magrs.Rig.default()
    master, slave, name = _pty()
    emu = Emulator(rig, rate_hz=1000, seed=4)
    rd = SerialReader(name, rig=rig)
    os.close(slave)

    def feed():
        with contextlib.suppress(OSError):  # the plug gets pulled under it
            emu.stream(_writer(master), frames=5000)

    def pull_the_plug():  # mid-stream, once some frames are in
        while rd.counters.frames < 300:
            time.sleep(0.01)
        os.close(master)

    for fn in (feed, pull_the_plug):
        threading.Thread(target=fn, daemon=True).start()
    out = tmp_path / "rec.h5"
    res = record(name, out, rig, reader=rd)
    rd.close()
    assert res.reason == "port" and name in res.error and "lost" in res.error
    rec = magrs.read_recording(out)
    assert rec.n_frames == res.frames == res.counters.frames >= 300
    assert np.all(np.diff(rec.t) > 0)
    assert rec.source == "measured"


def test_record_reports_a_stall(tmp_path):
    master, slave, name = _pty()
    t0 = time.monotonic()
    res = record(name, tmp_path / "r.h5", magrs.Rig.default(), stall_timeout=0.3)
    assert res.reason == "port" and "stalled" in res.error and "0.3 s" in res.error
    assert 0.25 < time.monotonic() - t0 < 3
    assert magrs.read_recording(tmp_path / "r.h5").n_frames == 0
    os.close(master)
    os.close(slave)


def test_record_reconnects_to_the_same_path(tmp_path):
    """The device vanishes and reappears behind the same path (a symlink, as a
    udev rule gives): --reconnect picks it up and counts the frames in between."""
    rig = magrs.Rig.default()
    link = tmp_path / "magrs-port"
    m1, s1, n1 = _pty()
    os.symlink(n1, link)
    rd = SerialReader(str(link), rig=rig, reconnect=True, reconnect_timeout=10)
    os.close(s1)

    def device():
        Emulator(rig, rate_hz=1000, seed=1).stream(_writer(m1), frames=200)
        while rd.counters.frames < 200:
            time.sleep(0.01)
        os.close(m1)
        time.sleep(0.3)
        m2, s2, n2 = _pty()
        os.symlink(n2, tmp_path / "tmp-link")
        os.replace(tmp_path / "tmp-link", link)
        while rd.counters.reconnects < 1:
            time.sleep(0.01)
        Emulator(rig, rate_hz=1000, seed=2, seq_start=1000).stream(_writer(m2), frames=200)
        time.sleep(1.0)
        os.close(m2)
        os.close(s2)

    th = threading.Thread(target=device, daemon=True)
    th.start()
    out = tmp_path / "rec.h5"
    res = record(str(link), out, rig, frames=400, reader=rd)
    rd.close()
    th.join(timeout=10)
    c = res.counters
    assert (res.reason, res.frames, c.reconnects, c.lost_frames) == ("frames", 400, 1, 800)
    rec = magrs.read_recording(out)
    assert rec.n_frames == 400


def test_track_in_process_gives_live_poses(tmp_path):
    rig = magrs.Rig.default()
    master, slave, name = _pty()
    rd = SerialReader(name, rig=rig)
    emu = Emulator(rig, trajectory="circle", rate_hz=500, seed=3)
    truth = {}
    th = threading.Thread(
        target=emu.stream,
        args=(_writer(master),),
        kwargs={"frames": 400, "on_frame": lambda f, ok: truth.__setitem__(f.seq, f.pose)},
        daemon=True,
    )
    th.start()
    csv = tmp_path / "poses.csv"
    res = track(name, rig, frames=400, reader=rd, out=csv)
    rd.close()
    th.join()
    os.close(master)
    os.close(slave)
    lines = csv.read_text().splitlines()
    assert lines[0].startswith("seq,t,x,y,z") and len(lines) == 401
    rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    est = rows[:, 2:8]
    ref = np.array([truth[int(s)] for s in rows[:, 0]])
    pe, oe = magrs.pose_errors(est, ref)
    assert np.median(pe) < 0.5 and np.median(oe) < 1.0
    assert res.frames == 400 and res.latency_us.size == 400
    assert res.counters.lost_frames == 0


def test_track_rejects_unknown_models_and_pirnet():
    with pytest.raises(magrs.MagrsError, match="unknown model"):
        magrs.hardware.serial.Tracker(magrs.Rig.default(), model="nope")


def test_clear_error_for_a_missing_port(tmp_path):
    with pytest.raises(magrs.hardware.serial.SerialPortError, match="cannot open"):
        SerialReader(str(tmp_path / "no-such-tty"))


# ------------------------------------------------------------- the commands
def magrs_cmd(*args):
    exe = shutil.which("magrs")
    return [exe, *args] if exe else [sys.executable, "-m", "magrs.cli", *args]


@contextlib.contextmanager
def emulator(*args):
    """``magrs emulate`` on a new pseudo-terminal; yields (process, port path)."""
    p = subprocess.Popen(magrs_cmd("emulate", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.startswith("PORT "), (line, p.stderr.read() if p.poll() is not None else "")
        yield p, line.split()[1]
    finally:
        if p.poll() is None:
            p.terminate()
        p.wait(timeout=10)
        p.stdout.close()
        p.stderr.close()


def _recorded(stdout):
    m = re.search(r"recorded (\d+) frames", stdout)
    c = re.search(r"counters: (.*)", stdout)
    assert m and c, stdout
    return int(m.group(1)), dict(kv.split("=") for kv in c.group(1).split())


def test_record_sigint_leaves_every_frame_received(tmp_path):
    out = tmp_path / "rec.h5"
    with emulator("--rate", "200") as (_emu, port):
        rec = subprocess.Popen(magrs_cmd("record", port, "--out", str(out)), stdout=subprocess.PIPE, text=True)
        time.sleep(2.0)
        rec.send_signal(signal.SIGINT)
        stdout, _ = rec.communicate(timeout=20)
    assert rec.returncode == 130, stdout
    assert "stopped by Ctrl-C" in stdout
    n, counters = _recorded(stdout)
    r = magrs.read_recording(out)
    assert r.n_frames == n == int(counters["frames"]) > 100
    assert int(counters["lost_frames"]) == 0
    assert np.allclose(np.diff(r.t), 0.005)
    assert r.B.shape == (n, 25, 3) and r.source == "measured"


def test_record_port_lost_gives_a_clear_error_and_a_valid_file(tmp_path):
    out = tmp_path / "rec.h5"
    with emulator("--rate", "500") as (emu, port):
        rec = subprocess.Popen(
            magrs_cmd("record", port, "--out", str(out)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        time.sleep(1.5)
        emu.kill()  # the device vanishes mid-stream
        stdout, stderr = rec.communicate(timeout=20)
    assert rec.returncode == 3, (stdout, stderr)
    assert f"serial port {port}: lost" in stderr and "Traceback" not in stderr
    n, _ = _recorded(stdout)
    assert magrs.read_recording(out).n_frames == n > 100


def test_emulate_fault_log_matches_the_recorder_counters(tmp_path):
    log = tmp_path / "faults.jsonl"
    stats = tmp_path / "stats.json"
    out = tmp_path / "rec.h5"
    faults = ["--bit-flips", "0.03", "--drop-bytes", "0.03", "--truncate", "0.03", "--garbage", "0.03"]
    with emulator(
        "--rate", "1000", "--frames", "1500", "--linger", "0.5", "--seq-jump", "0.01", *faults, "--fault-log", str(log)
    ) as (
        emu,
        port,
    ):
        # the emulator closes its pseudo-terminal when done: the recorder then stops on the port loss
        p = subprocess.run(
            magrs_cmd("record", port, "--out", str(out), "--stats-json", str(stats)),
            capture_output=True,
            text=True,
            timeout=30,
        )
        emu.wait(timeout=10)
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    summary = lines[-1]["summary"]
    faults_logged = [x["fault"] for x in lines[:-1]]
    assert faults_logged.count("bit_flip") == summary["bit_flips"] > 0
    expected = summary["expected_counters"]
    got = json.loads(stats.read_text())["counters"]
    assert {k: got[k] for k in expected} == expected, p.stdout + p.stderr
    assert magrs.read_recording(out).n_frames == expected["frames"] == summary["intact"]


def test_track_command_json_and_poses_file(tmp_path):
    out = tmp_path / "poses.h5"
    with emulator("--rate", "400", "--trajectory", "circle") as (_emu, port):
        p = subprocess.run(
            magrs_cmd("track", port, "--frames", "300", "--json", "--out", str(out)),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert p.returncode == 0, p.stderr
    objs = [json.loads(x) for x in p.stdout.splitlines()]
    assert len(objs) == 300
    assert set(objs[0]) == {"seq", "t", "pose", "residual_uT", "converged", "latency_us"}
    pose = np.array([o["pose"] for o in objs])
    assert np.allclose(np.hypot(pose[:, 0], pose[:, 1]), 82.5, atol=1.0)
    assert np.allclose(pose[:, 2], 100.0, atol=1.0)
    assert all(o["converged"] for o in objs) and np.diff([o["seq"] for o in objs]).tolist() == [1] * 299
    est = magrs.read_poses(out)
    assert np.allclose(est.pose, pose, atol=1e-5) and est.converged.all()
    assert "latency us" in p.stderr


def _circle_error(tmp_path, name, extra):
    """Mean radial + height error (mm) of ``magrs track`` (with ``extra`` options) on
    100 frames of the emulator's exact-ring circle (radius 82.5 mm at z = 100 mm)."""
    out = tmp_path / f"{name}.h5"
    with emulator("--rate", "200", "--trajectory", "circle", "--model", "exact", "--seed", "3") as (_emu, port):
        p = subprocess.run(
            magrs_cmd("track", port, "--frames", "100", "--out", str(out), *extra),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert p.returncode == 0, p.stderr
    v = magrs.read_poses(out).pose
    return np.abs(np.hypot(v[:, 0], v[:, 1]) - 82.5).mean() + np.abs(v[:, 2] - 100.0).mean()


def test_track_with_a_calibrated_model_from_diagnose(tmp_path):
    """An exact-ring rig tracked through the pseudo-terminal with the model.json
    that magrs diagnose calibrated (finite magnet size): closer to the truth
    than the dipole."""
    from magrs.physics.datasets import measured_like
    from magrs.diagnose import diagnose

    rig = magrs.Rig.default()
    m = measured_like(rig, [], seed=1, repeats=5)
    diagnose(m.recording).write(tmp_path / "diag")
    model = tmp_path / "diag" / "model.json"
    err = {
        name: _circle_error(tmp_path, name, extra)
        for name, extra in (("dipole", []), ("calibrated", ["--model", str(model)]))
    }
    assert err["calibrated"] < 0.5 * err["dipole"], err


def test_track_with_the_lookup_table(tmp_path):
    """The paper's table compensation applied live: a table built from the exact
    ring corrects the dipole estimates of the emulator's exact-ring readings."""
    from magrs.solve.lut import build_lut

    rig = magrs.Rig.default()
    lut = build_lut(lambda p: magrs.simulate(rig, p, model="exact"), rig, n_orientations=60)
    lut.background_uT = np.zeros((25, 3))
    lut.save(tmp_path / "lut.npz")
    err = {
        name: _circle_error(tmp_path, name, extra)
        for name, extra in (("dipole", []), ("lut", ["--lut", str(tmp_path / "lut.npz")]))
    }
    assert err["lut"] < 0.5 * err["dipole"], err


def test_track_command_clear_errors(tmp_path):
    p = subprocess.run(
        magrs_cmd("track", "loop://", "--pirnet", "c.pt", "--lut", str(tmp_path / "l.npz")),
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and "l.npz" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(
        magrs_cmd("track", "loop://", "--view", "--frames", "1"),
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k != "DISPLAY"},
    )
    assert p.returncode == 2 and "--view" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(magrs_cmd("record", "/dev/no-such-tty", "--out", "x.h5"), capture_output=True, text=True)
    assert p.returncode == 2 and "cannot open" in p.stderr and "Traceback" not in p.stderr


def test_sustained_200hz_tracking_loses_no_frames():
    """20 s at 200 Hz through a pseudo-terminal with tracking on: no frame lost.
    The packet-to-pose latency is printed, not asserted."""
    rig = magrs.Rig.default()
    n = 4000
    with emulator("--rate", "200", "--trajectory", "circle", "--frames", str(n + 50)) as (_emu, port):
        res = track(port, rig, frames=n)
    c = res.counters
    assert res.frames == n
    assert (c.lost_frames, c.crc_failures, c.framing_errors, c.sequence_gaps) == (0, 0, 0, 0)
    lat = magrs.hardware.serial.latency_stats(res.latency_us)
    print(
        f"\nsustained 200 Hz x {n} frames: latency us mean {lat['mean']:.0f} p50 {lat['p50']:.0f} "
        f"p99 {lat['p99']:.0f} max {lat['max']:.0f}; lost {c.lost_frames}"
    )
