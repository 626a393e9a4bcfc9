"""The USB backend's own layers: pyusb's view of the virtual bus, the link protocol's
records, recovery inside a record, the firmware's own safety check, and libusb from the
wheel. (The driver specification for both backends is tests/test_units.py.)"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest
import usb.core
import usb.util

from drivers.sim.backend import simulated_hardware
from drivers.unit.interface import Block, DeviceLost, UnitState, UnitStateError
from drivers.usb_link import protocol as proto
from drivers.usb_link.backend import UsbUnit
from drivers.usb_link.virtual import VirtualBus


@pytest.fixture
def bus(quick_config, quick_rendered):
    bus = VirtualBus()
    for name, hw in simulated_hardware(quick_config.units, quick_rendered, quick_config.sequence.prf_hz, "fast").items():
        bus.plug(hw, f"SN-{name}")
    return bus


def test_pyusb_enumerates_the_virtual_units_like_real_devices(bus):
    devices = list(usb.core.find(find_all=True, idVendor=proto.VENDOR_ID, idProduct=proto.PRODUCT_ID, backend=bus))
    assert [d.serial_number for d in devices] == ["SN-A", "SN-B"]
    dev = devices[0]
    assert (dev.manufacturer, dev.product) == (proto.MANUFACTURER, proto.PRODUCT)
    endpoint = dev[0][(0, 0)][0]
    assert endpoint.bEndpointAddress == 0x81 and usb.util.endpoint_type(endpoint.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK


def test_a_unit_missing_from_the_bus_is_named_by_its_serial(bus):
    with pytest.raises(DeviceLost, match="unit A: no ULA-OP 256 with serial 'SN-X'"):
        UsbUnit("A", "SN-X", backend=bus)


def test_a_configured_unit_is_claimed_without_a_new_set_configuration(bus):
    """The kernel configures a device it enumerates; SET_CONFIGURATION again would reset
    its endpoints (and fail while another program holds an interface)."""
    configured, fresh = bus.units
    fresh.configuration = 0  # e.g. a device no kernel driver configured
    a, b = UsbUnit("A", "SN-A", backend=bus), UsbUnit("B", "SN-B", backend=bus)
    try:
        assert configured.set_configurations == 0
        assert fresh.set_configurations == 1 and fresh.configuration == proto.CONFIGURATION
    finally:
        a.close()
        b.close()


def test_libusb_from_the_wheel_loads_and_finds_no_unit_on_this_machine():
    # The real libusb path (libusb-package): nothing from the system, and no unit here.
    with pytest.raises(DeviceLost, match="serial 'UO256-LAB-1' on the USB bus"):
        UsbUnit("A", "UO256-LAB-1")


def block_of(volume: int = 7, n_tx: int = 3, n_samples: int = 16) -> Block:
    data = np.arange(n_tx * 256 * n_samples, dtype=np.int16).reshape(n_tx, 256, n_samples)
    return Block(
        "B",
        volume,
        volume * n_tx,
        tuple(range(n_tx)),
        tuple(10**18 + 333_333 * (volume * n_tx + i) for i in range(n_tx)),
        tuple(10**18 + 1500 + 333_333 * (volume * n_tx + i) for i in range(n_tx)),
        15.625e6,
        3.456e-6,
        data,
        zlib.crc32(data.tobytes()),
    )


def test_a_block_record_round_trips_field_by_field():
    b = block_of()
    head_tables, payload = proto.encode_block(b)
    head = head_tables[: proto.HEADER.size]
    h = proto.decode_header(head)
    assert (h.magic, h.volume, h.n_tx, h.n_samples) == (proto.BLOCK_MAGIC, 7, 3, 16)
    rest = head_tables[proto.HEADER.size :] + bytes(payload)
    assert len(rest) == h.rest_bytes
    back = proto.decode_block("B", h, head, bytearray(rest))
    assert dataclasses.replace(back, data=None) == dataclasses.replace(b, data=None)
    assert np.array_equal(back.data, b.data)


def test_damaged_records_are_protocol_errors():
    head_tables, _ = proto.encode_block(block_of())
    head = bytearray(head_tables[: proto.HEADER.size])
    tables = bytearray(head_tables[proto.HEADER.size :])
    tables[5] ^= 0x01  # a trigger time
    h = proto.decode_header(bytes(head))
    with pytest.raises(proto.ProtocolError, match="damaged header"):
        proto.decode_block("B", h, bytes(head), tables + bytes(h.rest_bytes - len(tables)))
    head[0:4] = b"JUNK"
    with pytest.raises(proto.ProtocolError, match="not a record header"):
        proto.decode_header(bytes(head))
    marker = bytearray(proto.encode_marker(proto.END_MAGIC))
    marker[20] ^= 0xFF
    with pytest.raises(proto.ProtocolError, match="damaged"):
        proto.decode_header(bytes(marker))


def test_status_and_settings_round_trip(quick_config):
    report = proto.StatusReport(UnitState.FAULT, ("over_temperature",), "burst", 12, 11, 1, 61.5, False)
    assert proto.decode_status(proto.encode_status(report)) == report
    u = quick_config.units[1]
    data = proto.encode_settings(u, quick_config.sequence, quick_config.probe, 6, "stream")
    assert proto.decode_settings(data) == (u, quick_config.sequence, quick_config.probe, 6, "stream")


def test_a_record_cut_off_mid_transfer_is_resent_whole(bus, quick_config, quick_rendered):
    cfg = quick_config
    units = {u.name: UsbUnit(u.name, f"SN-{u.name}", backend=bus) for u in cfg.units}
    for u in cfg.units:
        units[u.name].configure(u, cfg.sequence, cfg.probe, cfg.volumes)
    for name in ("B", "A"):
        units[name].arm()
    for name in ("B", "A"):
        units[name].start()
    device = next(v for v in bus.units if v.serial == "SN-A")
    serve, calls = device.bulk_in, []

    def cut_once(size, timeout_s):  # the hardware's side: the third transfer never comes
        calls.append(size)
        if len(calls) == 3:
            raise usb.core.USBTimeoutError("Operation timed out", -7, 110)
        return serve(size, timeout_s)

    device.bulk_in = cut_once
    blocks = [units["A"].read_block(2.0) for _ in range(cfg.volumes)]
    assert [b.volume for b in blocks] == list(range(cfg.volumes))
    assert all(np.array_equal(b.data, quick_rendered.rf["A"][b.volume]) for b in blocks)
    assert units["A"].link_counters["resyncs"] == 1
    for unit in units.values():
        unit.close()


def test_the_firmware_refuses_an_unsafe_sequence_the_host_did_not_check(bus, quick_config):
    # Bypass the driver's own check: the device side applies the same rules.
    cfg = quick_config
    dev = usb.core.find(idVendor=proto.VENDOR_ID, custom_match=lambda d: d.serial_number == "SN-A", backend=bus)
    hot = dataclasses.replace(cfg.sequence, voltage_v=cfg.probe.max_voltage_v * 2)
    with pytest.raises(usb.core.USBError) as stall:
        dev.ctrl_transfer(proto.REQUEST_OUT, proto.CONFIGURE, 0, 0, proto.encode_settings(cfg.units[0], hot, cfg.probe, cfg.volumes, "stream"))
    assert stall.value.errno == 32  # EPIPE: the control pipe stalled
    error = proto.decode_error(dev.ctrl_transfer(proto.REQUEST_IN, proto.LAST_ERROR, 0, 0, proto.MAX_CONTROL_DATA))
    assert isinstance(error, UnitStateError) and "max_voltage_v" in str(error)
    status = proto.decode_status(dev.ctrl_transfer(proto.REQUEST_IN, proto.STATUS, 0, 0, proto.STATUS_FORMAT.size))
    assert status.state is UnitState.IDLE
