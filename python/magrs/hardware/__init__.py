"""Hardware layer: the serial wire protocols, the port reader, recording, live
tracking and the microcontroller emulator (``docs/formats.md`` section 2,
``docs/serial.md``).

Modules, bottom up (each imports only those before it, plus):

* :mod:`~magrs.hardware.protocol`: constants, CRC, COBS, the packet codec,
  the binary / text / auto stream decoders, counters, counts to µT (bottom layer only);
* :mod:`~magrs.hardware.port`: :class:`Acquisition` (sequence, clock, units),
  :class:`ClockSync`, :class:`Frame`, :class:`SerialReader` (bottom layer only);
* :mod:`~magrs.hardware.record`: the acquisition loop, :func:`record`,
  :class:`RunResult` (bottom layer only);
* :mod:`~magrs.hardware.live`: :func:`track` through :class:`magrs.pipeline.Tracker`,
  :class:`TrackedPose`, the displays and pose sinks (also the pipeline);
* :mod:`~magrs.hardware.emulator`: :class:`Emulator`, ``magrs emulate``
  (protocol, and physics for the readings).
"""

from .emulator import EmittedFrame, Emulator, EmulatorReport, Faults, PtyPort, run_emulator
from .live import TrackedPose, live_pipeline, step_frame, track
from .port import Acquisition, ClockSync, Frame, SerialPortError, SerialReader
from .protocol import (
    MAGIC,
    PROTOCOLS,
    STATUS_OVERFLOW,
    STATUS_READY,
    STATUS_SKIPPED,
    AutoDecoder,
    BinaryDecoder,
    CobsError,
    Counters,
    Packet,
    PacketError,
    TextDecoder,
    cobs_decode,
    cobs_encode,
    counts_to_uT,
    crc16_ccitt_false,
    decode_packet,
    encode_packet,
    make_decoder,
    packet_payload,
    packet_size,
)
from .record import RunResult, latency_stats, record

__all__ = [
    "MAGIC",
    "PROTOCOLS",
    "STATUS_OVERFLOW",
    "STATUS_READY",
    "STATUS_SKIPPED",
    "Acquisition",
    "AutoDecoder",
    "BinaryDecoder",
    "ClockSync",
    "CobsError",
    "Counters",
    "EmittedFrame",
    "Emulator",
    "EmulatorReport",
    "Faults",
    "Frame",
    "Packet",
    "PacketError",
    "PtyPort",
    "RunResult",
    "SerialPortError",
    "SerialReader",
    "TextDecoder",
    "TrackedPose",
    "cobs_decode",
    "cobs_encode",
    "counts_to_uT",
    "crc16_ccitt_false",
    "decode_packet",
    "encode_packet",
    "latency_stats",
    "live_pipeline",
    "make_decoder",
    "packet_payload",
    "packet_size",
    "record",
    "run_emulator",
    "step_frame",
    "track",
]
