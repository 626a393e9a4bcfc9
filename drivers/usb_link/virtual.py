"""A virtual USB bus: ULA-OP 256 units as pyusb sees real ones, for tests and rehearsals.

:class:`VirtualBus` is a pyusb backend (``usb.backend.IBackend``): ``usb.core.find(backend=
bus)`` returns ordinary ``usb.core.Device`` objects, and every descriptor read, control
and bulk transfer of the USB driver goes through pyusb's own code to here. Behind each
device is a :class:`~drivers.unit.device_model.SimulatedHardware`, the same unit model the
simulated backend calls in-process, serving the device side of
:mod:`drivers.usb_link.protocol`. Only the hardware is virtual: errors come back as pyusb's
``USBError`` with libusb's codes (timeout, pipe, no device), so the driver's recovery is
the code that will meet a real unit.
"""

from __future__ import annotations

import array
import errno
import itertools
from types import SimpleNamespace

import usb.backend
import usb.core
import usb.util
from usb.backend.libusb1 import LIBUSB_ERROR_NO_DEVICE, LIBUSB_ERROR_PIPE

from drivers.unit.device_model import EndpointStall, LinkDown, SimulatedHardware
from drivers.unit.interface import DeviceLost, UnitError, UnitState
from drivers.usb_link import protocol as proto

# libusb's error codes, as its pyusb backend reports them
_TIMEOUT = ("Operation timed out", -7, errno.ETIMEDOUT)
_PIPE = ("Pipe error", LIBUSB_ERROR_PIPE, errno.EPIPE)
_NO_DEVICE = ("No such device (it may have been disconnected)", LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)
_GET_DESCRIPTOR, _STRING = 0x06, 0x03
_LANGID_EN_US = 0x0409
_BUS = 3  # where the virtual units sit


def _error(kind) -> usb.core.USBError:
    return (usb.core.USBTimeoutError if kind is _TIMEOUT else usb.core.USBError)(*kind)


class VirtualUnit:
    """The USB function of one unit: descriptors, endpoint 0 and the bulk-IN data pipe."""

    def __init__(self, hardware: SimulatedHardware, serial: str, port: int):
        self.hardware = hardware
        self.serial = serial
        self.port = port
        self.address = port + 1
        self.generation = 0  # counts enumerations: a handle from before a replug is dead
        self.configuration = proto.CONFIGURATION  # the kernel configures a device it enumerates
        self.set_configurations = 0  # SET_CONFIGURATION requests seen (each resets the endpoints)
        self.halted = False
        self.last_error = b""
        self._segments: list[memoryview] = []  # the record being sent: header + tables, payload
        self._position = (0, 0)  # (segment, offset) of its next byte

    @property
    def present(self) -> bool:
        """On the bus: powered (not disconnected for good) and its cable in."""
        return self.hardware.state is not UnitState.DISCONNECTED and self.hardware.link_up()

    def unplugged(self) -> None:
        self.generation += 1
        self.address += 1  # it comes back at a new address, as a re-enumerated device does

    # ---------------------------------------------------------------- endpoint 0
    def control_out(self, request: int, data: bytes) -> None:
        hw = self.hardware
        try:
            if request == proto.CONFIGURE:
                hw.configure(*proto.decode_settings(data))
            elif request == proto.ARM:
                hw.arm()
            elif request == proto.START:
                hw.start()
            elif request == proto.STOP:
                hw.stop()
            elif request == proto.HOLD:
                hw.hold()
            elif request == proto.REARM:
                volume = proto.decode_volume(data)
                if volume < 0:
                    raise proto.ProtocolError(f"unit {hw.name}: re-arm at volume {volume}")
                hw.rearm(volume)
            elif request == proto.RESUME:
                hw.resume()
            elif request == proto.RESYNC:
                self._position = (0, 0)  # the record in progress is sent again from its start
            else:
                raise proto.ProtocolError(f"unit {hw.name}: unknown request 0x{request:02x}")
        except UnitError as exc:
            self.last_error = proto.encode_error(exc)
            raise _error(_PIPE) from None  # the control pipe STALLs a refused command

    def control_in(self, request: int, value: int, index: int) -> bytes:
        if request == _GET_DESCRIPTOR and value >> 8 == _STRING:
            strings = {1: proto.MANUFACTURER, 2: proto.PRODUCT, 3: self.serial}
            k = value & 0xFF
            body = _LANGID_EN_US.to_bytes(2, "little") if k == 0 else strings[k].encode("utf-16-le")
            return bytes([2 + len(body), _STRING]) + body
        if request == proto.STATUS:
            s = self.hardware.status()
            return proto.encode_status(proto.StatusReport(s.state, s.faults, self.hardware.mode, s.volumes_acquired, s.blocks_delivered, s.backlog, s.temperature_c, s.run_complete))
        if request == proto.LAST_ERROR:
            return self.last_error
        if request == proto.HELD_AFTER:
            held = self.hardware.held_after
            return proto.encode_volume(proto.NOT_HOLDING if held is None else held)
        raise _error(_PIPE)

    # ---------------------------------------------------------------- bulk IN
    def bulk_in(self, size: int, timeout_s: float) -> memoryview:
        """Up to ``size`` bytes of the current record, never past the end of one of its
        segments (header + tables, payload): the host sees short transfers there."""
        if self.halted:
            raise _error(_PIPE)
        if not self._segments:
            self._next_record(timeout_s)
        k, offset = self._position
        segment = self._segments[k]
        chunk = segment[offset : offset + size]
        offset += len(chunk)
        if offset < len(segment):
            self._position = (k, offset)
        elif k + 1 < len(self._segments):
            self._position = (k + 1, 0)
        else:
            self._segments, self._position = [], (0, 0)
        return chunk

    def _next_record(self, timeout_s: float) -> None:
        hw = self.hardware
        try:
            block = hw.next_block(timeout_s)
        except EndpointStall:
            self.halted = True
            raise _error(_PIPE) from None
        except LinkDown:
            self.unplugged()
            raise _error(_NO_DEVICE) from None
        except DeviceLost:
            raise _error(_NO_DEVICE) from None
        except UnitError as exc:  # not running, or tripped
            self.last_error = proto.encode_error(exc)
            self._segments = [memoryview(proto.encode_marker(proto.REFUSED_MAGIC))]
            return
        if block is not None:
            head, payload = proto.encode_block(block)
            self._segments = [memoryview(head), payload]
        elif hw.exhausted():
            self._segments = [memoryview(proto.encode_marker(proto.END_MAGIC))]
        else:
            raise _error(_TIMEOUT)


class VirtualBus(usb.backend.IBackend):
    """A pyusb backend whose bus holds only the virtual units plugged into it."""

    def __init__(self):
        super().__init__()
        self.units: list[VirtualUnit] = []
        self._ports = itertools.count(1)

    def plug(self, hardware: SimulatedHardware, serial: str) -> VirtualUnit:
        unit = VirtualUnit(hardware, serial, next(self._ports))
        self.units.append(unit)
        return unit

    # ---------------------------------------------------------------- descriptors
    def enumerate_devices(self):
        return [u for u in self.units if u.present]

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev: VirtualUnit):
        return SimpleNamespace(
            bLength=18, bDescriptorType=usb.util.DESC_TYPE_DEVICE, bcdUSB=0x0320, bDeviceClass=0xFF, bDeviceSubClass=0, bDeviceProtocol=0,
            bMaxPacketSize0=9, idVendor=proto.VENDOR_ID, idProduct=proto.PRODUCT_ID, bcdDevice=0x0100, iManufacturer=1, iProduct=2,
            iSerialNumber=3, bNumConfigurations=1, address=dev.address, bus=_BUS, port_number=dev.port, port_numbers=(dev.port,), speed=usb.util.SPEED_SUPER,
        )  # fmt: skip

    def get_configuration_descriptor(self, dev, config):
        return SimpleNamespace(
            bLength=9,
            bDescriptorType=usb.util.DESC_TYPE_CONFIG,
            wTotalLength=9 + 9 + 7,
            bNumInterfaces=1,
            bConfigurationValue=proto.CONFIGURATION,
            iConfiguration=0,
            bmAttributes=0xC0,
            bMaxPower=0,
            extra_descriptors=[],
        )

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError(f"no interface {intf}, alternate setting {alt}")
        return SimpleNamespace(
            bLength=9,
            bDescriptorType=usb.util.DESC_TYPE_INTERFACE,
            bInterfaceNumber=proto.INTERFACE,
            bAlternateSetting=0,
            bNumEndpoints=1,
            bInterfaceClass=0xFF,
            bInterfaceSubClass=0,
            bInterfaceProtocol=0,
            iInterface=0,
            extra_descriptors=[],
        )

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if ep != 0:
            raise IndexError(f"no endpoint {ep}")
        return SimpleNamespace(
            bLength=7,
            bDescriptorType=usb.util.DESC_TYPE_ENDPOINT,
            bEndpointAddress=proto.EP_DATA_IN,
            bmAttributes=usb.util.ENDPOINT_TYPE_BULK,
            wMaxPacketSize=proto.MAX_PACKET,
            bInterval=0,
            bRefresh=0,
            bSynchAddress=0,
            extra_descriptors=[],
        )

    # ---------------------------------------------------------------- handles
    def open_device(self, dev: VirtualUnit):
        if not dev.present:
            raise _error(_NO_DEVICE)
        return SimpleNamespace(unit=dev, generation=dev.generation, configuration=dev.configuration)

    def _live(self, handle) -> VirtualUnit:
        unit = handle.unit
        if handle.generation != unit.generation or not unit.present:
            raise _error(_NO_DEVICE)
        return unit

    def close_device(self, handle) -> None:
        pass

    def set_configuration(self, handle, config_value) -> None:
        unit = self._live(handle)
        unit.configuration = handle.configuration = config_value
        unit.set_configurations += 1

    def get_configuration(self, handle) -> int:
        self._live(handle)
        return handle.configuration

    def claim_interface(self, handle, intf) -> None:
        self._live(handle)

    def release_interface(self, handle, intf) -> None:
        pass

    def is_kernel_driver_active(self, handle, intf) -> bool:
        return False

    def clear_halt(self, handle, ep) -> None:
        self._live(handle).halted = False

    # ---------------------------------------------------------------- transfers
    def ctrl_transfer(self, handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        unit = self._live(handle)
        if usb.util.ctrl_direction(bmRequestType) == usb.util.CTRL_OUT:
            unit.control_out(bRequest, bytes(data))
            return len(data)
        reply = unit.control_in(bRequest, wValue, wIndex)[: len(data)]
        memoryview(data).cast("B")[: len(reply)] = reply
        return len(reply)

    def bulk_read(self, handle, ep, intf, buff: array.array, timeout):
        unit = self._live(handle)
        if ep != proto.EP_DATA_IN:
            raise _error(_PIPE)
        chunk = unit.bulk_in(len(buff) * buff.itemsize, (timeout or 3_600_000) / 1000.0)
        memoryview(buff).cast("B")[: len(chunk)] = chunk
        return len(chunk)
