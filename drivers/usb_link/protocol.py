"""The USB link protocol between the host and a ULA-OP 256 unit (docs/usb-protocol.md).

The vendor's own protocol is not public; this module is the one place that knows the
framing, so adapting to the real firmware means rewriting this file only. Both sides use
it: the host driver (:mod:`drivers.usb_link.backend`) and the virtual device
(:mod:`drivers.usb_link.virtual`).

- Commands are vendor control transfers on endpoint 0. A refused command STALLs the
  control pipe; the host then asks ``LAST_ERROR`` why.
- Channel data come on one bulk-IN endpoint as records: a fixed header, per-transmit
  tables, then the int16 payload. A record never shares a transfer with the next one, so
  a transfer may end short at a record's end, never inside another record.
All integers are little-endian.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import asdict, dataclass

import numpy as np

from drivers.unit.interface import Block, DeviceLost, UnitError, UnitFault, UnitState, UnitStateError
from drivers.unit.settings import MODES, LinkMode, ProbeSettings, SequenceSettings, UnitSettings

# Placeholder identity (pid.codes test VID): set these to the firmware's.
VENDOR_ID = 0x1209
PRODUCT_ID = 0x0256
MANUFACTURER = "MSD Lab, University of Florence"
PRODUCT = "ULA-OP 256"
CONFIGURATION = 1  # bConfigurationValue of the one configuration
INTERFACE = 0
EP_DATA_IN = 0x81
MAX_PACKET = 1024  # USB 3.0 SuperSpeed bulk
MAX_TRANSFER = 1 << 20  # the host asks for at most this much per bulk transfer

# Vendor control requests (bmRequestType: OUT 0x40, IN 0xC0; recipient device)
REQUEST_OUT, REQUEST_IN = 0x40, 0xC0
CONFIGURE = 0x01  # OUT, data: settings (JSON, UTF-8)
ARM = 0x02
START = 0x03
STOP = 0x04
RESYNC = 0x05  # OUT: abandon the record being sent; the next transfer starts its record anew
HOLD = 0x06  # OUT (master): no trigger after the volume being fired; HELD_AFTER says which
REARM = 0x07  # OUT (slave), data: VOLUME_FORMAT: restart its event count aligned at that volume
RESUME = 0x08  # OUT (master): fire on after a hold
STATUS = 0x10  # IN: STATUS_FORMAT
LAST_ERROR = 0x11  # IN: one byte ERROR_KINDS code, then the message (UTF-8)
HELD_AFTER = 0x12  # IN: VOLUME_FORMAT, the volume a master holds after (-1: none started; NOT_HOLDING)
VOLUME_FORMAT = struct.Struct("<q")
NOT_HOLDING = -2
MAX_CONTROL_DATA = 0xFFFF

STATUS_FORMAT = struct.Struct("<BBBBIIIf")  # state, fault flags, mode, run complete, acquired, delivered, backlog, temperature C
STATES = tuple(UnitState)
FAULT_FLAGS = ("over_temperature", "transmit_fault")
ERROR_KINDS = {1: UnitStateError, 2: UnitFault, 3: DeviceLost}

# Data records
BLOCK_MAGIC, END_MAGIC, REFUSED_MAGIC = b"ULAB", b"ULAE", b"ULAR"
VERSION = 1
HEADER = struct.Struct("<4sHHQQHHddII")  # magic, version, n_tx, volume, event0, n_channels, n_samples, fs_hz, t0_s, payload crc32, header crc32


class ProtocolError(UnitError):
    """Bytes from the unit that do not follow this protocol (the link is out of step)."""


# --------------------------------------------------------------------------- commands
def encode_settings(unit: UnitSettings, sequence: SequenceSettings, probe: ProbeSettings, volumes: int, mode: LinkMode) -> bytes:
    data = json.dumps({"unit": asdict(unit), "sequence": asdict(sequence), "probe": asdict(probe), "volumes": volumes, "mode": mode}, separators=(",", ":")).encode()
    if len(data) > MAX_CONTROL_DATA:
        raise ProtocolError(f"unit {unit.name}: settings of {len(data)} bytes exceed one control transfer")
    return data


def decode_settings(data: bytes) -> tuple[UnitSettings, SequenceSettings, ProbeSettings, int, str]:
    """Device side of :func:`encode_settings` (JSON only: nothing is evaluated)."""
    try:
        d = json.loads(bytes(data).decode())
        return (UnitSettings(**_tuples(d["unit"])), SequenceSettings(**_tuples(d["sequence"])), ProbeSettings(**_tuples(d["probe"])), int(d["volumes"]), str(d["mode"]))
    except (ValueError, KeyError, TypeError) as exc:
        raise ProtocolError(f"malformed settings: {exc}") from None


def encode_volume(volume: int) -> bytes:
    return VOLUME_FORMAT.pack(volume)


def decode_volume(data: bytes) -> int:
    if len(data) != VOLUME_FORMAT.size:
        raise ProtocolError(f"a volume of {len(data)} bytes, expected {VOLUME_FORMAT.size}")
    return VOLUME_FORMAT.unpack(bytes(data))[0]


def _tuples(value):
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


@dataclass(frozen=True)
class StatusReport:
    state: UnitState
    faults: tuple[str, ...]
    mode: str
    volumes_acquired: int
    blocks_delivered: int
    backlog: int
    temperature_c: float
    run_complete: bool


def encode_status(s: StatusReport) -> bytes:
    flags = sum(1 << k for k, f in enumerate(FAULT_FLAGS) if f in s.faults)
    return STATUS_FORMAT.pack(STATES.index(s.state), flags, MODES.index(s.mode), s.run_complete, s.volumes_acquired, s.blocks_delivered, s.backlog, s.temperature_c)


def decode_status(data: bytes) -> StatusReport:
    if len(data) != STATUS_FORMAT.size:
        raise ProtocolError(f"status of {len(data)} bytes, expected {STATUS_FORMAT.size}")
    state, flags, mode, complete, acquired, delivered, backlog, temperature = STATUS_FORMAT.unpack(bytes(data))
    if state >= len(STATES) or mode >= len(MODES):
        raise ProtocolError(f"status with unknown state {state} or mode {mode}")
    faults = tuple(f for k, f in enumerate(FAULT_FLAGS) if flags >> k & 1)
    return StatusReport(STATES[state], faults, MODES[mode], acquired, delivered, backlog, temperature, bool(complete))


def encode_error(exc: UnitError) -> bytes:
    kind = next((k for k, cls in ERROR_KINDS.items() if isinstance(exc, cls)), 1)
    return bytes([kind]) + str(exc).encode()[: MAX_CONTROL_DATA - 1]


def decode_error(data: bytes) -> UnitError:
    data = bytes(data)
    if not data or data[0] not in ERROR_KINDS:
        return ProtocolError(f"unreadable error report {data[:16]!r}")
    return ERROR_KINDS[data[0]](data[1:].decode(errors="replace"))


# --------------------------------------------------------------------------- data records
@dataclass(frozen=True)
class RecordHeader:
    magic: bytes
    n_tx: int
    volume: int
    event0: int
    n_channels: int
    n_samples: int
    fs_hz: float
    t0_s: float
    payload_crc: int
    header_crc: int

    @property
    def tables_bytes(self) -> int:
        return self.n_tx * (2 + 8 + 8)

    @property
    def rest_bytes(self) -> int:
        """What follows the header: the tables, then the payload."""
        return self.tables_bytes + self.n_tx * self.n_channels * self.n_samples * 2


def _tables(block: Block) -> bytes:
    return np.asarray(block.tx_index, "<u2").tobytes() + np.asarray(block.trigger_ns, "<i8").tobytes() + np.asarray(block.unit_clock_ns, "<i8").tobytes()


def encode_block(block: Block) -> tuple[bytes, memoryview]:
    """Device side: (header + tables, payload view) of one block record."""
    n_tx, n_channels, n_samples = block.data.shape
    tables = _tables(block)
    fields = (BLOCK_MAGIC, VERSION, n_tx, block.volume, block.event0, n_channels, n_samples, block.fs_hz, block.t0_s, block.crc32)
    head = HEADER.pack(*fields, 0)[:-4]
    head += struct.pack("<I", zlib.crc32(tables, zlib.crc32(head)))
    return head + tables, memoryview(np.ascontiguousarray(block.data, "<i2")).cast("B")


def encode_marker(magic: bytes) -> bytes:
    """An END (the run's last block was sent) or REFUSED (the unit cannot send: it is
    not running, or it tripped; LAST_ERROR says why) record."""
    head = HEADER.pack(magic, VERSION, 0, 0, 0, 0, 0, 0.0, 0.0, 0, 0)[:-4]
    return head + struct.pack("<I", zlib.crc32(head))


def decode_header(data: bytes) -> RecordHeader:
    if len(data) != HEADER.size:
        raise ProtocolError(f"record header of {len(data)} bytes, expected {HEADER.size}")
    fields = HEADER.unpack(bytes(data))
    h = RecordHeader(fields[0], *fields[2:])
    if h.magic not in (BLOCK_MAGIC, END_MAGIC, REFUSED_MAGIC) or fields[1] != VERSION:
        raise ProtocolError(f"not a record header (magic {h.magic!r}, version {fields[1]})")
    if h.magic != BLOCK_MAGIC and zlib.crc32(bytes(data[:-4])) != h.header_crc:
        raise ProtocolError(f"damaged {h.magic!r} record header")
    return h


def decode_block(unit: str, h: RecordHeader, head: bytes, rest: bytes | bytearray) -> Block:
    """Host side: the block of a record (header bytes, then tables + payload)."""
    tables = bytes(memoryview(rest)[: h.tables_bytes])
    if zlib.crc32(tables, zlib.crc32(bytes(head[:-4]))) != h.header_crc:
        raise ProtocolError(f"unit {unit}: damaged header of the block record of volume {h.volume}")
    n = h.n_tx
    tx_index = np.frombuffer(tables, "<u2", n)
    trigger_ns = np.frombuffer(tables, "<i8", n, 2 * n)
    clock_ns = np.frombuffer(tables, "<i8", n, 10 * n)
    data = np.frombuffer(rest, "<i2", offset=h.tables_bytes).reshape(n, h.n_channels, h.n_samples)
    return Block(
        unit=unit,
        volume=h.volume,
        event0=h.event0,
        tx_index=tuple(int(v) for v in tx_index),
        trigger_ns=tuple(int(v) for v in trigger_ns),
        unit_clock_ns=tuple(int(v) for v in clock_ns),
        fs_hz=h.fs_hz,
        t0_s=h.t0_s,
        data=data,
        crc32=h.payload_crc,
    )
