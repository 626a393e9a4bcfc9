"""The USB backend: a ULA-OP 256 unit driven through pyusb (protocol: docs/usb-protocol.md).

The unit is found by vendor/product id and serial number. The link's failures are
handled here, each counted in :attr:`UsbUnit.link_counters`:

- a timeout with nothing received is "no block yet" (``read_block`` returns None); one
  in the middle of a record, or bytes out of step, make the unit resend the record;
- a stalled data endpoint is cleared (clear halt) and the read retried;
- a short transfer is followed by reads for the rest of the record;
- a unit gone from the bus (cable out) is waited for, up to ``reconnect_timeout_s``, and
  found again by its serial; it kept acquiring into its memory meanwhile, so nothing is
  lost. Not back in time: :class:`DeviceLost`.

Retries are bounded per call (``MAX_LINK_RETRIES``).
"""

from __future__ import annotations

import errno
import time
from collections import Counter

import usb.core
import usb.util
from usb.backend.libusb1 import LIBUSB_ERROR_NO_DEVICE, LIBUSB_ERROR_PIPE

from drivers.unit.interface import Block, DeviceLost, UnitDriver, UnitError, UnitState, UnitStatus
from drivers.unit.settings import LinkMode, ProbeSettings, SequenceSettings, UnitSettings
from drivers.usb_link import protocol as proto

RECONNECT_TIMEOUT_S = 5.0  # how long a unit may be off the bus before it counts as lost
RECONNECT_POLL_S = 0.05
MAX_LINK_RETRIES = 5  # recoveries (clear halt, resync, reconnect) within one call
COMMAND_TIMEOUT_MS = 2000
RECORD_TIMEOUT_MS = 2000  # for the rest of a record whose header arrived


class _Recovered(Exception):
    """The link was put right (halt cleared, record resent, unit found again): retry."""


def default_backend():
    """libusb 1.0 from the ``libusb-package`` wheel: nothing needed from the system."""
    import libusb_package

    backend = libusb_package.get_libusb1_backend()
    if backend is None:
        raise UnitError("no libusb backend: the libusb-package wheel's library did not load")
    return backend


class UsbUnit(UnitDriver):
    def __init__(self, name: str, serial: str, backend=None, reconnect_timeout_s: float = RECONNECT_TIMEOUT_S):
        self.name = name
        self.serial = serial
        self.reconnect_timeout_s = reconnect_timeout_s
        self.link_counters: Counter[str] = Counter()
        self._backend = backend or default_backend()
        self._dev = self._find()
        if self._dev is None:
            raise DeviceLost(f"unit {name}: no ULA-OP 256 with serial {serial!r} on the USB bus (vendor 0x{proto.VENDOR_ID:04x}, product 0x{proto.PRODUCT_ID:04x})")
        self._claim()
        self._gone: str | None = None  # why this host no longer talks to the unit (lost, closed)
        self._closed = False

    # ---------------------------------------------------------------- discovery
    def _find(self) -> usb.core.Device | None:
        def ours(dev) -> bool:
            try:
                return dev.serial_number == self.serial
            except (usb.core.USBError, ValueError):
                return False  # a device whose strings cannot be read is not ours

        return usb.core.find(idVendor=proto.VENDOR_ID, idProduct=proto.PRODUCT_ID, custom_match=ours, backend=self._backend)

    def _claim(self) -> None:
        try:
            if self._dev.is_kernel_driver_active(proto.INTERFACE):
                self._dev.detach_kernel_driver(proto.INTERFACE)
        except NotImplementedError:
            pass  # a platform without kernel drivers to detach
        # A device the kernel enumerated is configured already; setting it again resets
        # its endpoints, and fails while another program has an interface claimed.
        try:
            configured = self._dev.get_active_configuration().bConfigurationValue == proto.CONFIGURATION
        except usb.core.USBError:  # "Configuration not set": an unconfigured device
            configured = False
        if not configured:
            self._dev.set_configuration(proto.CONFIGURATION)
        usb.util.claim_interface(self._dev, proto.INTERFACE)

    def _reconnect(self) -> None:
        """The unit left the bus: wait for it to come back (by serial) and claim it again."""
        usb.util.dispose_resources(self._dev)
        deadline = time.monotonic() + self.reconnect_timeout_s
        while time.monotonic() < deadline:
            dev = self._find()
            if dev is not None:
                try:
                    self._dev = dev
                    self._claim()
                except usb.core.USBError:
                    usb.util.dispose_resources(dev)
                else:
                    self.link_counters["reconnects"] += 1
                    return
            time.sleep(RECONNECT_POLL_S)
        self._gone = f"unit {self.name}: gone from the USB bus (serial {self.serial!r}) and not back within {self.reconnect_timeout_s:g} s"
        raise DeviceLost(self._gone)

    # ---------------------------------------------------------------- transfers
    def _recover(self, exc: usb.core.USBError) -> None:
        """Put the link right after ``exc`` and raise :class:`_Recovered`, or re-raise."""
        code = exc.errno
        if code == errno.ENODEV or exc.backend_error_code == LIBUSB_ERROR_NO_DEVICE:
            self._reconnect()
        elif code == errno.EPIPE or exc.backend_error_code == LIBUSB_ERROR_PIPE:
            self.link_counters["stalls"] += 1
            self._dev.clear_halt(proto.EP_DATA_IN)
        else:
            raise UnitError(f"unit {self.name}: USB error: {exc}") from None
        self._resync()
        raise _Recovered

    def _resync(self) -> None:
        self._dev.ctrl_transfer(proto.REQUEST_OUT, proto.RESYNC, 0, 0, b"", COMMAND_TIMEOUT_MS)

    def _with_retries(self, action):
        if self._gone:
            raise DeviceLost(self._gone)
        for _ in range(MAX_LINK_RETRIES):
            try:
                return action()
            except _Recovered:
                continue
            except usb.core.USBError as exc:  # the link failed again while being put right
                try:
                    self._recover(exc)
                except _Recovered:
                    continue
        raise UnitError(f"unit {self.name}: the USB link failed {MAX_LINK_RETRIES} times in a row")

    def _command(self, request: int, data: bytes = b"") -> None:
        def send():
            try:
                self._dev.ctrl_transfer(proto.REQUEST_OUT, request, 0, 0, data, COMMAND_TIMEOUT_MS)
            except usb.core.USBError as exc:
                if exc.errno == errno.EPIPE or exc.backend_error_code == LIBUSB_ERROR_PIPE:
                    raise self._refusal() from None  # the unit refused the command
                self._recover(exc)

        self._with_retries(send)

    def _query(self, request: int, length: int) -> bytes:
        def ask():
            try:
                return bytes(self._dev.ctrl_transfer(proto.REQUEST_IN, request, 0, 0, length, COMMAND_TIMEOUT_MS))
            except usb.core.USBError as exc:
                self._recover(exc)

        return self._with_retries(ask)

    def _refusal(self) -> UnitError:
        return proto.decode_error(self._query(proto.LAST_ERROR, proto.MAX_CONTROL_DATA))

    def _read(self, size: int, timeout_ms: int, first: bool) -> bytearray | None:
        """Exactly ``size`` bytes of the data pipe, over as many transfers as it takes.
        None if ``first`` and nothing arrived within ``timeout_ms``."""
        out = bytearray(size)
        view, got = memoryview(out), 0
        while got < size:
            try:
                chunk = self._dev.read(proto.EP_DATA_IN, min(size - got, proto.MAX_TRANSFER), timeout_ms if first and got == 0 else RECORD_TIMEOUT_MS)
            except usb.core.USBTimeoutError:
                if first and got == 0:
                    return None
                self.link_counters["resyncs"] += 1  # a record cut off: have it sent again
                self._resync()
                raise _Recovered from None
            except usb.core.USBError as exc:
                self._recover(exc)
            if len(chunk) < min(size - got, proto.MAX_TRANSFER):
                self.link_counters["short_transfers"] += 1
            view[got : got + len(chunk)] = chunk
            got += len(chunk)
        return out

    def _read_record(self, timeout_ms: int) -> Block | None:
        head = self._read(proto.HEADER.size, timeout_ms, first=True)
        if head is None:
            return None
        try:
            h = proto.decode_header(head)
            if h.magic == proto.END_MAGIC:
                return None
            if h.magic == proto.REFUSED_MAGIC:
                raise self._refusal()
            rest = self._read(h.rest_bytes, timeout_ms, first=False)
            return proto.decode_block(self.name, h, head, rest)
        except proto.ProtocolError:
            self.link_counters["resyncs"] += 1
            self._resync()
            raise _Recovered from None

    # ---------------------------------------------------------------- the driver interface
    def _configure(self, unit: UnitSettings, sequence: SequenceSettings, probe: ProbeSettings, volumes: int, mode: LinkMode) -> None:
        self._command(proto.CONFIGURE, proto.encode_settings(unit, sequence, probe, volumes, mode))

    def arm(self) -> None:
        self._command(proto.ARM)

    def start(self) -> None:
        self._command(proto.START)

    def _read_block(self, timeout_s: float) -> Block | None:
        return self._with_retries(lambda: self._read_record(max(1, round(timeout_s * 1000))))

    def stop(self) -> None:
        self._command(proto.STOP)

    def hold(self) -> int:
        self._command(proto.HOLD)
        held = proto.decode_volume(self._query(proto.HELD_AFTER, proto.VOLUME_FORMAT.size))
        if held == proto.NOT_HOLDING:
            raise UnitError(f"unit {self.name}: accepted HOLD but reports no hold")
        return held

    def _rearm(self, volume: int) -> None:
        self._command(proto.REARM, proto.encode_volume(volume))

    def resume(self) -> None:
        self._command(proto.RESUME)

    def status(self) -> UnitStatus:
        if self._gone:
            return UnitStatus(self.name, UnitState.DISCONNECTED, 0, 0, 0, float("nan"))
        s = proto.decode_status(self._query(proto.STATUS, proto.STATUS_FORMAT.size))
        return UnitStatus(self.name, s.state, s.volumes_acquired, s.blocks_delivered, s.backlog, s.temperature_c, s.faults, s.run_complete)

    def close(self) -> None:
        """Stop the unit if it is acquiring, release the interface; never raises."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.status().state in (UnitState.ARMED, UnitState.RUNNING, UnitState.FAULT):
                self.stop()
            usb.util.release_interface(self._dev, proto.INTERFACE)
        except (UnitError, usb.core.USBError):
            pass  # gone or failing: there is nothing left to release on the unit's side
        finally:
            usb.util.dispose_resources(self._dev)
            self._gone = self._gone or f"unit {self.name}: closed"
