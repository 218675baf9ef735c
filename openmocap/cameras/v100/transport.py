"""USB transport for NaturalPoint cameras over pyusb: find, claim, bulk read and write.

The driver calls pyusb in two ways: methods of a device object (``read``,
``write``, ``set_configuration``, descriptors ...), and the module functions
gathered in :class:`UsbApi`. A fake device (``fake.py``) provides both, so the
whole driver runs in the tests without hardware or libusb.

Every byte written and read can be logged (:class:`ByteLog`) to a JSON Lines
file that :meth:`openmocap.cameras.v100.fake.FakeV100.from_log` replays.
"""

from __future__ import annotations

import errno
import json
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import usb.core
import usb.util

from openmocap.cameras.v100.protocol import KNOWN_PRODUCTS, NOT_CAMERAS, VENDOR_ID
from openmocap.errors import InputError

NO_DEVICE_CODES = (-4,)
"""libusb's LIBUSB_ERROR_NO_DEVICE, as pyusb reports it in ``backend_error_code``."""


class TransportError(OSError):
    """A USB transfer failed."""


class TransportTimeout(TransportError, TimeoutError):
    """A transfer timed out (the device sent nothing in time)."""


class DeviceGone(TransportError):
    """The device is no longer there (unplugged, or powered off)."""


class UsbApi:
    """The pyusb module functions the driver uses."""

    def find(self, vendor: int) -> list[Any]:
        """Every device with this vendor id; InputError when libusb is missing."""
        try:
            return list(usb.core.find(find_all=True, idVendor=vendor))
        except usb.core.NoBackendError:
            raise InputError("usb", "no libusb backend for pyusb: install libusb-1.0 "
                                    "(Debian/Ubuntu: apt install libusb-1.0-0)") from None

    def claim_interface(self, device: Any, interface: int) -> None:
        usb.util.claim_interface(device, interface)

    def release_interface(self, device: Any, interface: int) -> None:
        usb.util.release_interface(device, interface)

    def dispose_resources(self, device: Any) -> None:
        usb.util.dispose_resources(device)

    def get_string(self, device: Any, index: int) -> str | None:
        if not index:
            return None
        return usb.util.get_string(device, index)


USB = UsbApi()
"""The pyusb calls in use; tests replace it with a :class:`~openmocap.cameras.v100.fake.FakeUsb`."""


def _api(api: UsbApi | None) -> UsbApi:
    return USB if api is None else api


def is_candidate(product_id: int, product_ids: Iterable[int] | None) -> bool:
    """Whether a NaturalPoint device may be a V100: listed in ``product_ids``, or, with
    none given, any product that is not a known head tracker or pointer (UNVERIFIED)."""
    if product_ids is not None:
        return product_id in set(product_ids)
    return product_id not in NOT_CAMERAS


def find_devices(product_ids: Iterable[int] | None = None, *, api: UsbApi | None = None,
                 all_products: bool = False) -> list[Any]:
    """NaturalPoint devices (vendor 0x131D), in bus/address order.

    ``product_ids`` restricts the products; ``None`` takes every product
    except the known head trackers and pointers, ``all_products`` every one.
    """
    devices = _api(api).find(VENDOR_ID)
    if not all_products:
        devices = [d for d in devices if is_candidate(d.idProduct, product_ids)]
    return sorted(devices, key=lambda d: (getattr(d, "bus", 0) or 0,
                                          getattr(d, "address", 0) or 0))


def device_label(device: Any) -> str:
    """``bus 1 address 5 (131d:0125 OptiTrack camera (probably C120))``."""
    name = KNOWN_PRODUCTS.get(device.idProduct, "unknown NaturalPoint product")
    return (f"bus {getattr(device, 'bus', '?')} address {getattr(device, 'address', '?')} "
            f"({device.idVendor:04x}:{device.idProduct:04x} {name})")


def describe(device: Any, api: UsbApi | None = None) -> str:
    """A text dump of the device's descriptors and strings."""
    api = _api(api)
    lines = [device_label(device)]
    for field in ("bcdUSB", "bDeviceClass", "bDeviceSubClass", "bDeviceProtocol",
                  "bMaxPacketSize0", "idVendor", "idProduct", "bcdDevice",
                  "bNumConfigurations"):
        value = getattr(device, field, None)
        if value is not None:
            lines.append(f"  {field} = 0x{value:04x}")
    for field in ("iManufacturer", "iProduct", "iSerialNumber"):
        index = getattr(device, field, 0)
        try:
            text = api.get_string(device, index)
        except (usb.core.USBError, ValueError, NotImplementedError) as err:
            text = f"<unreadable: {err}>"
        lines.append(f"  {field} = {text!r}")
    for config in device:
        lines.append(f"  configuration {config.bConfigurationValue}: "
                     f"{config.bNumInterfaces} interface(s)")
        for interface in config:
            lines.append(
                f"    interface {interface.bInterfaceNumber} alt {interface.bAlternateSetting}: "
                f"class 0x{interface.bInterfaceClass:02x}, {interface.bNumEndpoints} endpoint(s)")
            for ep in interface:
                address = ep.bEndpointAddress
                direction = "IN" if usb.util.endpoint_direction(address) == usb.util.ENDPOINT_IN \
                    else "OUT"
                kind = {usb.util.ENDPOINT_TYPE_BULK: "bulk", usb.util.ENDPOINT_TYPE_INTR:
                        "interrupt", usb.util.ENDPOINT_TYPE_ISO: "isochronous"}.get(
                    usb.util.endpoint_type(ep.bmAttributes), "control")
                lines.append(f"      endpoint 0x{address:02x} {direction} {kind}, "
                             f"max packet {ep.wMaxPacketSize}")
    return "\n".join(lines)


class ByteLog:
    """Every byte in and out, one JSON object per line (replayable by the fake device).

    Lines: ``{"t": s, "dir": "out", "ep": 2, "data": "14 01"}``, ``{"t": s, "dir": "in",
    "ep": 130, "data": "..."}``, ``{"t": s, "dir": "in", "ep": 130, "error": "timeout"}``
    (or ``"gone"``, or another message), and ``{"t": s, "dir": "note", "text": "..."}``.
    ``t`` is seconds since the log was opened.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._start = time.perf_counter()
        self._lock = threading.Lock()

    def _write(self, record: dict[str, Any]) -> None:
        record = {"t": round(time.perf_counter() - self._start, 6), **record}
        with self._lock:
            if self._file.closed:
                return
            self._file.write(json.dumps(record) + "\n")
            self._file.flush()

    def out(self, endpoint: int, data: bytes) -> None:
        self._write({"dir": "out", "ep": endpoint, "data": bytes(data).hex(" ")})

    def into(self, endpoint: int, data: bytes) -> None:
        self._write({"dir": "in", "ep": endpoint, "data": bytes(data).hex(" ")})

    def error(self, direction: str, endpoint: int, error: str) -> None:
        self._write({"dir": direction, "ep": endpoint, "error": error})

    def note(self, text: str) -> None:
        self._write({"dir": "note", "text": text})

    def close(self) -> None:
        with self._lock:
            self._file.close()


def read_byte_log(path: str | Path) -> list[dict[str, Any]]:
    """The records of a :class:`ByteLog` file; raises InputError naming the bad line."""
    path = Path(path)
    records = []
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "byte log not found") from None
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            if record.get("dir") in ("in", "out") and "data" in record:
                record["bytes"] = bytes.fromhex(record["data"])
        except (json.JSONDecodeError, ValueError, AttributeError) as err:
            raise InputError(f"{path}:{number}", f"not a byte-log line: {err}") from None
        records.append(record)
    return records


def _is_timeout(err: usb.core.USBError) -> bool:
    return isinstance(err, usb.core.USBTimeoutError) or err.errno == errno.ETIMEDOUT


def _is_gone(err: usb.core.USBError) -> bool:
    return err.errno == errno.ENODEV or err.backend_error_code in NO_DEVICE_CODES


class UsbTransport:
    """Bulk transfers to and from one device's interface.

    Parameters
    ----------
    device : a pyusb device (or a fake one).
    configuration, interface : to set and claim (relatives: 1 and 0).
    out_endpoint, in_endpoint : endpoint addresses; None takes the interface's
        first bulk OUT and bulk IN endpoints from its descriptors.
    log : logs every byte both ways.
    """

    def __init__(self, device: Any, *, configuration: int = 1, interface: int = 0,
                 out_endpoint: int | None = None, in_endpoint: int | None = None,
                 api: UsbApi | None = None, log: ByteLog | None = None) -> None:
        self.device = device
        self.configuration = configuration
        self.interface = interface
        self.out_endpoint = out_endpoint
        self.in_endpoint = in_endpoint
        self.api = _api(api)
        self.log = log
        self.detached = False
        self.is_open = False

    @property
    def label(self) -> str:
        return device_label(self.device)

    def open(self) -> None:
        """Set the configuration, detach a kernel driver, claim the interface, find endpoints."""
        dev = self.device
        try:
            try:
                bound = dev.is_kernel_driver_active(self.interface)
            except NotImplementedError:  # not on every platform
                bound = False
            if bound:
                dev.detach_kernel_driver(self.interface)
                self.detached = True
            try:
                active = dev.get_active_configuration()
            except usb.core.USBError:
                active = None  # unconfigured
            if active is None or active.bConfigurationValue != self.configuration:
                dev.set_configuration(self.configuration)
            self.api.claim_interface(dev, self.interface)
            self._endpoints(dev.get_active_configuration())
        except usb.core.USBError as err:
            if _is_gone(err):
                raise DeviceGone(f"{self.label}: unplugged ({err.strerror})") from None
            if err.errno == errno.EACCES:
                raise InputError(self.label, "permission denied: see the README for the "
                                             "udev rule that gives users the camera") from None
            raise TransportError(f"{self.label}: {err.strerror or err}") from None
        self.is_open = True

    def _endpoints(self, config: Any) -> None:
        interface = None
        for candidate in config:
            if candidate.bInterfaceNumber == self.interface:
                interface = candidate
                break
        if interface is None:
            raise InputError(self.label, f"configuration {self.configuration} has no interface "
                                         f"{self.interface}")
        bulk_in, bulk_out = [], []
        for ep in interface:
            if usb.util.endpoint_type(ep.bmAttributes) != usb.util.ENDPOINT_TYPE_BULK:
                continue
            if usb.util.endpoint_direction(ep.bEndpointAddress) == usb.util.ENDPOINT_IN:
                bulk_in.append(ep.bEndpointAddress)
            else:
                bulk_out.append(ep.bEndpointAddress)
        for attr, found, what in (("out_endpoint", bulk_out, "OUT"),
                                  ("in_endpoint", bulk_in, "IN")):
            wanted = getattr(self, attr)
            if wanted is None:
                if not found:
                    raise InputError(self.label, f"interface {self.interface} has no bulk {what} "
                                                 "endpoint")
                setattr(self, attr, found[0])
            elif wanted not in found:
                raise InputError(self.label, f"no bulk {what} endpoint 0x{wanted:02x} (the "
                                             f"interface has {[hex(a) for a in found]})")

    def write(self, data: bytes, timeout_ms: int = 1000) -> None:
        """One bulk OUT transfer."""
        assert self.out_endpoint is not None, "open() first"
        data = bytes(data)
        if self.log is not None:
            self.log.out(self.out_endpoint, data)
        try:
            self.device.write(self.out_endpoint, data, timeout_ms)
        except usb.core.USBError as err:
            raise self._error("out", self.out_endpoint, err) from None

    def read(self, size: int = 16384, timeout_ms: int = 1000) -> bytes:
        """One bulk IN transfer (up to ``size`` bytes)."""
        assert self.in_endpoint is not None, "open() first"
        try:
            data = bytes(self.device.read(self.in_endpoint, size, timeout_ms))
        except usb.core.USBError as err:
            raise self._error("in", self.in_endpoint, err) from None
        if self.log is not None:
            self.log.into(self.in_endpoint, data)
        return data

    def _error(self, direction: str, endpoint: int, err: usb.core.USBError) -> TransportError:
        if _is_timeout(err):
            kind, error = "timeout", TransportTimeout(f"{self.label}: timed out")
        elif _is_gone(err):
            kind, error = "gone", DeviceGone(f"{self.label}: unplugged ({err.strerror})")
        else:
            kind = err.strerror or str(err)
            error = TransportError(f"{self.label}: {kind}")
        if self.log is not None:
            self.log.error(direction, endpoint, kind)
        return error

    def close(self) -> None:
        """Release the interface (and give a detached kernel driver its device back)."""
        if not self.is_open:
            return
        self.is_open = False
        try:
            self.api.release_interface(self.device, self.interface)
            if self.detached:
                self.device.attach_kernel_driver(self.interface)
        except (usb.core.USBError, NotImplementedError):
            pass  # unplugged, or the platform cannot: nothing left to give back
        finally:
            self.api.dispose_resources(self.device)
