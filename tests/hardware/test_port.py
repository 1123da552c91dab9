"""Acquisition and the port reader (magrs.hardware.port): sequence and clock tracking, protocol
detection, real pseudo-terminals, loop:// and socket:// URLs."""

import math
import os
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import magrs
from magrs.hardware.emulator import Emulator, Faults
from magrs.hardware.port import Acquisition, ClockSync, SerialPortError, SerialReader
from magrs.hardware.protocol import (
    STATUS_SKIPPED,
    AutoDecoder,
    cobs_encode,
    counts_to_uT,
    crc16_ccitt_false,
    encode_packet,
    packet_payload,
)

from ._support import open_pty, writer

serial = pytest.importorskip("serial")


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


def test_first_partial_segment_is_a_sync_discard():
    wire = encode_packet(5, 0, 0.1, np.ones((4, 3), np.int16))
    acq = Acquisition("binary")
    frames = acq.feed(wire[40:] + wire + wire.replace(b"\x00", b"") + b"\x00")
    assert [f.seq for f in frames] == [5, 5]
    c = acq.counters
    assert (c.sync_discards, c.framing_errors, c.seq_resets) == (1, 0, 1)


def test_feed_takes_any_bytes_like_object_and_names_anything_else():
    wire = encode_packet(5, 0, 0.1, np.ones((4, 3), np.int16))
    for data in (wire, bytearray(wire), memoryview(wire), np.frombuffer(wire, np.uint8)):
        acq = Acquisition("binary")
        assert [f.seq for f in acq.feed(data)] == [5] and acq.counters.bytes == len(wire)
    for bad in (12, "abc", None, np.frombuffer(wire, np.uint8).astype(np.int64)):
        with pytest.raises(magrs.MagrsError, match="data: expected bytes"):
            Acquisition("binary").feed(bad)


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


def test_clock_sync_window_end_rounds_as_the_window_test():
    # a 200 Hz sample one window after the window's first, where t - start rounds to
    # just under 1 s but t >= start + 1 s: it is the current window's (t - start < window)
    start, t = 4095015000 * 1e-6, 4096015000 * 1e-6
    assert t - start < 1.0 and t >= start + 1.0
    cs = ClockSync(window_s=1.0)
    cs.update(start, start + 10.0)
    cs.update(t, t + 9.0)  # a lower offset in the same window: the running minimum
    assert cs.offset_s == pytest.approx(9.0, abs=1e-9)


class _ReferenceClock:
    """The windowed-minimum clock fit written plainly (np.polyfit), the oracle of ClockSync."""

    def __init__(self, window_s, n_windows):
        self.w, self.n, self.mins, self.cur, self.start = window_s, n_windows, [], None, 0.0
        self.offset_s, self.drift, self.t_ref = math.nan, 0.0, 0.0

    def update(self, t, th):
        o = th - t
        if self.cur is not None and (t - self.start >= self.w or t < self.start):
            self.mins = (self.mins + [self.cur])[-self.n :]
            self.cur = None
            if len(self.mins) == 1:
                (self.t_ref, self.offset_s), self.drift = self.mins[0], 0.0
            else:
                tm = np.array([m[0] for m in self.mins])
                self.t_ref = float(tm.mean())
                self.drift, self.offset_s = np.polyfit(tm - self.t_ref, [m[1] for m in self.mins], 1)
        if self.cur is None:
            self.cur, self.start = (t, o), t
        elif o < self.cur[1]:
            self.cur = (t, o)
        if not self.mins:
            self.t_ref, self.offset_s = self.cur

    def host_time(self, t):
        return t + self.offset_s + self.drift * (t - self.t_ref)


@pytest.mark.parametrize("seed", range(6))
def test_clock_sync_equals_the_reference_fit(seed):
    # drift, jitter, 200 Hz ticks on window ends, MCU times near 2^32 us, the clock going back
    rng = np.random.default_rng(seed)
    w, n = [(1.0, 120), (0.05, 3), (0.1, 10)][seed % 3]
    cs, ref = ClockSync(window_s=w, n_windows=n), _ReferenceClock(w, n)
    tu, drift, off = 4_094_000_000 + int(rng.integers(0, 10**6)), rng.normal(0, 1e-4), rng.normal(0, 1e3)
    for _ in range(3000):
        tu += int(rng.choice([5000, 4999, 5001, 100_000])) if rng.random() > 0.01 else -int(rng.integers(0, 3 * 10**6))
        t = tu * 1e-6
        th = off + (1 + drift) * t + rng.exponential(2e-4)
        cs.update(t, th)
        ref.update(t, th)
        assert cs.host_time(t) == pytest.approx(ref.host_time(t), rel=0, abs=1e-6)
        assert cs.offset_s == pytest.approx(ref.offset_s, rel=1e-9, abs=1e-9)
        assert cs.drift == pytest.approx(ref.drift, rel=1e-6, abs=1e-9)  # 0.001 ppm


def test_auto_detects_either_protocol():
    rig = magrs.Rig.default()
    for proto in ("binary", "text"):
        emu = Emulator(rig, protocol=proto, seed=3)
        acq = Acquisition("auto")
        frames = [f for _, b in emu.packets(50) for f in acq.feed(b)]
        assert acq.protocol == proto and len(frames) == 50
        assert isinstance(acq.decoder, AutoDecoder)
        assert acq.counters.crc_failures + acq.counters.framing_errors + acq.counters.sync_discards == 0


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


@pytest.mark.parametrize("protocol", ["binary", "text"])
def test_pty_frames_bit_exact_in_order_and_counters_exact(protocol):
    rig = magrs.Rig.default()
    rig.sensor.range_uT = 200.0
    master, slave, name = open_pty()
    emitted = []
    faults = Faults(bit_flips=0.03, drop_bytes=0.03, truncate=0.03, garbage=0.03, seq_jump=0.02, seed=2)
    emu = Emulator(rig, trajectory="random-walk", protocol=protocol, faults=faults, skip=0.005, seed=9, rate_hz=2000)
    n = 1500
    with SerialReader(name, protocol=protocol, rig=rig) as rd:
        th = threading.Thread(
            target=emu.stream,
            args=(writer(master),),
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


def test_clear_error_for_a_missing_port(tmp_path):
    with pytest.raises(SerialPortError, match="cannot open"):
        SerialReader(str(tmp_path / "no-such-tty"))


def test_a_replaced_range_applies_to_the_next_binary_packet():
    from magrs.hardware import protocol as P

    acq = Acquisition("binary", range_uT=800.0)
    packet = lambda seq: P.encode_packet(seq, seq, 0.125, np.full((2, 3), 3000), [1, 1])  # noqa: E731
    assert acq.feed(packet(0))[0].B[0].tolist() == [375.0, 375.0, 375.0]  # 0.125 uT: exact in f32
    acq.range_uT = 200.0
    f = acq.feed(packet(1))[0]
    assert f.B[0].tolist() == [200.0, 200.0, 200.0] and f.saturated.all()


@pytest.mark.parametrize("protocol", ["binary", "auto"])
def test_a_replaced_per_axis_range_applies_whatever_its_memory(protocol):
    # a misaligned float64 (N, 3) range (a view into a byte buffer) is read like an aligned
    # copy, not refused per read (a TypeError escaped feed); after auto-detection chose binary
    # a range never resolved before is resolved (a None sentinel matched range_uT = None)
    from magrs.hardware import protocol as P

    packet = lambda seq: P.encode_packet(seq, seq, 0.125, np.full((2, 3), 3000), [1, 1])  # noqa: E731
    raw = np.zeros(6 * 8 + 1, np.uint8)
    mis = np.frombuffer(raw.data, dtype=np.float64, count=6, offset=1).reshape(2, 3)
    mis[...] = [[100.0, 200.0, 400.0], [300.0, 1000.0, 50.0]]
    assert not mis.flags.aligned
    acq = Acquisition(protocol, range_uT=800.0)
    assert acq.feed(packet(0))[0].B[0].tolist() == [375.0, 375.0, 375.0]
    acq.range_uT = mis
    f = acq.feed(packet(1))[0]
    assert f.B.tolist() == [[100.0, 200.0, 375.0], [300.0, 375.0, 50.0]]
    assert f.saturated.tolist() == [[True, True, False], [True, False, True]]
    acq.range_uT = None  # type: ignore[assignment]
    with pytest.raises(TypeError):
        acq.feed(packet(2))


def test_busy_poll_reads_every_frame_and_times_out_like_the_sleeping_wait():
    """``busy_poll``: bytes waited for by polling (no sleep) give the same frames through a real
    pty, and an idle port still returns after ``timeout``."""
    rig = magrs.Rig.default()
    master, slave, name = open_pty()
    emu = Emulator(rig, seed=2, rate_hz=2000)
    emitted = []
    with SerialReader(name, protocol="binary", rig=rig, busy_poll=True, timeout=0.02) as rd:
        t0 = time.monotonic()
        assert rd.read() == [] and 0.015 < time.monotonic() - t0 < 1.0  # nothing sent: back after the timeout
        keep = {"frames": 300, "realtime": False, "on_frame": lambda f, ok: emitted.append(f)}
        th = threading.Thread(target=emu.stream, args=(writer(master),), kwargs=keep)
        th.start()
        got = []
        t_end = time.monotonic() + 30
        while len(got) < 300 and time.monotonic() < t_end:
            got += rd.read()
        th.join()
    os.close(master)
    os.close(slave)
    assert [f.seq for f in got] == [f.seq for f in emitted]
