"""A fake V100 for the tests: the pyusb calls the driver uses, canned replies, replayed
packets, and pyusb's timeout and no-device errors on cue.

:class:`FakeV100` is a device object (descriptors, ``read``, ``write``,
kernel-driver calls); :class:`FakeUsb` stands in for the pyusb module
functions (:class:`~openmocap.cameras.v100.transport.UsbApi`). Point the
driver at them with ``transport.USB = FakeUsb([FakeV100(...)])`` (or pass
``api=``).

Streaming: after ``12`` (start) with video on (``14 00``), each read returns
the next transfer of ``frames``: an ``(n, 3)`` runs array is encoded as the
camera would send it (:func:`~openmocap.cameras.v100.protocol.encode_frame`),
``bytes`` are sent as they are. ``rate`` paces frames in real time;
``transfer_size`` splits each frame's bytes into transfers of that size.
"""

from __future__ import annotations

import errno
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from itertools import cycle
from pathlib import Path
from typing import Any

import numpy as np
import usb.core

from openmocap.cameras.v100.protocol import VENDOR_ID, ProtocolConfig, encode_frame
from openmocap.cameras.v100.transport import UsbApi, read_byte_log

FAKE_PRODUCT_ID = 0x01FF
"""A made-up product id (the V100's real one is not published)."""

BULK = 0x02


def timeout_error() -> usb.core.USBTimeoutError:
    """What pyusb (libusb 1.0 backend) raises when a transfer times out."""
    return usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)


def no_device_error() -> usb.core.USBError:
    """What pyusb (libusb 1.0 backend) raises once the device is unplugged."""
    return usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)


def make_info_reply(serial: int = 0x0102, rate: int = 100, size: tuple[int, int] = (640, 480),
                    threshold: int = 150) -> bytes:
    """A 16-byte device-info reply in the layout inferred from the relatives."""
    reply = bytearray(16)
    reply[0], reply[1] = 16, 0x40
    reply[5:7] = serial.to_bytes(2, "big")
    reply[10] = rate
    reply[11:13] = size[0].to_bytes(2, "big")
    reply[13:15] = size[1].to_bytes(2, "big")
    reply[15] = threshold
    return bytes(reply)


STATUS_REPLY = bytes((0x07, 0x20, 0x00, 0x01, 0x12, 0x34, 0x00))


class FakeEndpoint:
    def __init__(self, address: int, attributes: int = BULK, max_packet: int = 64) -> None:
        self.bEndpointAddress = address
        self.bmAttributes = attributes
        self.wMaxPacketSize = max_packet


class FakeInterface:
    def __init__(self, endpoints: list[FakeEndpoint], number: int = 0) -> None:
        self.bInterfaceNumber = number
        self.bAlternateSetting = 0
        self.bInterfaceClass = 0xFF
        self.bNumEndpoints = len(endpoints)
        self.endpoints = endpoints

    def __iter__(self) -> Iterator[FakeEndpoint]:
        return iter(self.endpoints)


class FakeConfiguration:
    def __init__(self, interfaces: list[FakeInterface], value: int = 1) -> None:
        self.bConfigurationValue = value
        self.bNumInterfaces = len(interfaces)
        self.interfaces = interfaces

    def __iter__(self) -> Iterator[FakeInterface]:
        return iter(self.interfaces)


class FakeV100:
    """A V100 on a fake bus.

    Parameters
    ----------
    serial, rate, size, threshold : what its device-info reply says.
    info_reply, status_reply : canned replies (None: no reply at all).
    frames : what it streams: runs arrays and/or raw ``bytes`` transfers.
    rate : pace frames at this many per second (None: as fast as read).
    loop : stream ``frames`` again and again.
    transfer_size : split each frame's bytes into transfers of this size.
    endpoints : (OUT, IN) bulk endpoint addresses; ``extra_endpoints`` adds others.
    kernel_driver : a kernel driver is bound to interface 0.
    configured : the active configuration value, or None (unconfigured).
    power_up : bytes the first read returns (the relatives send 6 after power-up).
    unplug_after : transfers streamed before the device disappears (None: never).
    timeout_sleep : seconds a timed-out read waits (tests keep it 0).
    origin : with ``rate``, a ``clock()`` time at which frame 0 of ``frames`` was
        exposed, shared by several fakes: they then film one scene on one clock
        (a fake started later skips the frames it missed), as free-running
        cameras do. Default: each fake's own start command.
    """

    def __init__(self, *, serial: int = 0x0102, rate: float | None = None,
                 size: tuple[int, int] = (640, 480), threshold: int = 150,
                 info_reply: bytes | None | str = "default",
                 status_reply: bytes | None = STATUS_REPLY,
                 frames: Iterable[np.ndarray | bytes] = (), loop: bool = False,
                 transfer_size: int | None = None, endpoints: tuple[int, int] = (0x02, 0x82),
                 extra_endpoints: tuple[FakeEndpoint, ...] = (), kernel_driver: bool = False,
                 configured: int | None = 1, power_up: bytes = b"",
                 unplug_after: int | None = None, product_id: int = FAKE_PRODUCT_ID,
                 bus: int = 1, address: int = 5, timeout_sleep: float = 0.0,
                 origin: float | None = None,
                 protocol: ProtocolConfig | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.idVendor = VENDOR_ID
        self.idProduct = product_id
        self.bus, self.address = bus, address
        self.bcdUSB, self.bDeviceClass, self.bDeviceSubClass, self.bDeviceProtocol = \
            0x0200, 0xFF, 0xFF, 0xFF
        self.bMaxPacketSize0, self.bcdDevice, self.bNumConfigurations = 64, 0x0100, 1
        self.iManufacturer, self.iProduct, self.iSerialNumber = 1, 2, 3
        self.strings = {1: "NaturalPoint", 2: "Fake V100", 3: f"{serial:06d}"}
        out_ep, in_ep = endpoints
        self.configuration = FakeConfiguration([FakeInterface(
            [FakeEndpoint(out_ep), FakeEndpoint(in_ep), *extra_endpoints])])
        self.out_endpoint, self.in_endpoint = out_ep, in_ep
        self.configured = configured
        self.kernel_driver = kernel_driver
        self.info_reply = (make_info_reply(serial, int(rate or 100), size, threshold)
                           if info_reply == "default" else info_reply)
        self.status_reply = status_reply
        self.frame_source = list(frames)
        self.loop = loop
        self.rate = rate
        self.transfer_size = transfer_size
        self.power_up = power_up
        self.unplug_after = unplug_after
        self.timeout_sleep = timeout_sleep
        self.origin = origin
        self.protocol = protocol or ProtocolConfig()
        self.clock, self.sleep = clock, sleep
        # What the driver did:
        self.written: list[bytes] = []
        self.claimed: set[int] = set()
        self.detached = 0
        self.disposed = False
        self.leds = 0
        self.threshold: int | None = None
        self.imager: dict[tuple[int, int], int] = {}
        self.frames_sent = 0
        self.transfers_sent = 0
        # State:
        self.gone = False
        self.video_on = False
        self.started = False
        self._timeouts = 0
        self._replies: deque[bytes] = deque()
        self._transfers: deque[bytes] = deque()
        self._frames: Iterator[np.ndarray | bytes] = iter(())
        self._start = 0.0
        self._replay: deque[dict[str, Any]] | None = None
        self.expected_out: list[bytes] = []
        self._lock = threading.RLock()

    @classmethod
    def from_log(cls, path: str | Path, **kwargs: Any) -> FakeV100:
        """A device whose reads return, in order, what a :class:`ByteLog` recorded coming in
        (its timeouts as timeouts, its unplug as an unplug); ``expected_out`` holds what the
        log recorded going out, to compare with :attr:`written`."""
        records = read_byte_log(path)
        device = cls(info_reply=None, status_reply=None, **kwargs)
        device._replay = deque(r for r in records if r.get("dir") == "in")
        device.expected_out = [r["bytes"] for r in records
                               if r.get("dir") == "out" and "bytes" in r]
        return device

    # Cues -----------------------------------------------------------------------
    def unplug(self) -> None:
        """From now on every call fails as pyusb does for a vanished device."""
        with self._lock:
            self.gone = True

    def time_out(self, reads: int = 1) -> None:
        """The next ``reads`` reads time out."""
        with self._lock:
            self._timeouts += reads

    # pyusb device API -----------------------------------------------------------
    def __iter__(self) -> Iterator[FakeConfiguration]:
        return iter([self.configuration])

    def get_active_configuration(self) -> FakeConfiguration:
        self._check()
        if self.configured is None:
            raise usb.core.USBError("Configuration not set", None, None)
        return self.configuration

    def set_configuration(self, value: int | None = None) -> None:
        self._check()
        if self.kernel_driver:
            raise usb.core.USBError("Resource busy", -6, errno.EBUSY)
        if value not in (None, self.configuration.bConfigurationValue):
            raise usb.core.USBError("Invalid configuration", -2, errno.EINVAL)
        self.configured = self.configuration.bConfigurationValue

    def is_kernel_driver_active(self, interface: int) -> bool:
        self._check()
        return self.kernel_driver

    def detach_kernel_driver(self, interface: int) -> None:
        self._check()
        self.kernel_driver = False
        self.detached += 1

    def attach_kernel_driver(self, interface: int) -> None:
        self._check()
        self.kernel_driver = True

    def write(self, endpoint: int, data: bytes, timeout: int | None = None) -> int:
        with self._lock:
            self._check()
            if endpoint != self.out_endpoint:
                raise usb.core.USBError("Invalid parameter", -2, errno.EINVAL)
            if 0 not in self.claimed:
                raise usb.core.USBError("Resource busy (interface not claimed)", -6, errno.EBUSY)
            data = bytes(data)
            self.written.append(data)
            if self._replay is None:
                self._command(data)
            return len(data)

    def read(self, endpoint: int, size: int, timeout: int | None = None) -> array:
        with self._lock:
            self._check()
            if endpoint != self.in_endpoint:
                raise usb.core.USBError("Invalid parameter", -2, errno.EINVAL)
            if 0 not in self.claimed:
                raise usb.core.USBError("Resource busy (interface not claimed)", -6, errno.EBUSY)
            if self._timeouts:
                self._timeouts -= 1
                return self._time_out()
            if self._replay is not None:
                return self._replayed()
            if self._replies:
                return array("B", self._replies.popleft()[:size])
            if self.power_up:
                data, self.power_up = self.power_up, b""
                return array("B", data)
            if not (self.started and self.video_on):
                return self._time_out()
            if self.unplug_after is not None and self.transfers_sent >= self.unplug_after:
                self.gone = True
                raise no_device_error()
            if not self._transfers and not self._next_frame():
                return self._time_out()
            if self.rate:
                due = self._start + self.frames_sent / self.rate
                wait = due - self.clock()
                limit = (timeout or 1000) / 1000.0
                if wait > limit:
                    self.sleep(limit)
                    raise timeout_error()
                if wait > 0:
                    self.sleep(wait)
            data = self._transfers.popleft()
            self.transfers_sent += 1
            if len(data) > size:
                self._transfers.appendleft(data[size:])
                data = data[:size]
            return array("B", data)

    # Internals ------------------------------------------------------------------
    def _check(self) -> None:
        if self.gone:
            raise no_device_error()

    def _time_out(self) -> array:
        if self.timeout_sleep:
            self.sleep(self.timeout_sleep)
        raise timeout_error()

    def _replayed(self) -> array:
        assert self._replay is not None
        if not self._replay:
            return self._time_out()
        record = self._replay.popleft()
        error = record.get("error")
        if error == "timeout":
            return self._time_out()
        if error == "gone":
            self.gone = True
            raise no_device_error()
        if error:
            raise usb.core.USBError(str(error), -99, errno.EIO)
        return array("B", record["bytes"])

    def _command(self, data: bytes) -> None:
        op = data[0] if data else None
        if op == 0x17 and self.info_reply is not None:
            self._replies.append(self.info_reply)
        elif op == 0x1D and self.status_reply is not None:
            self._replies.append(self.status_reply)
        elif op == 0x12:
            self.started = True
            self._start = self.clock()
            self.frames_sent = 0
            self._transfers.clear()
            self._frames = cycle(self.frame_source) if self.loop and self.frame_source \
                else iter(self.frame_source)
            if self.origin is not None and self.rate:
                missed = max(0, int((self._start - self.origin) * self.rate))
                for _ in range(missed):
                    next(self._frames, None)
                self._start, self.frames_sent = self.origin, missed
        elif op == 0x13:
            self.started = False
        elif op == 0x14 and len(data) >= 2:
            self.video_on = data[1] == 0x00
        elif op == 0x10 and len(data) >= 3:
            self.leds = (self.leds & ~data[2]) | (data[1] & data[2])
        elif op == 0x15 and len(data) >= 2:
            self.threshold = data[1]
        elif op == 0x23 and len(data) >= 4:
            self.imager[(data[1], data[2])] = data[3]

    def _next_frame(self) -> bool:
        item = next(self._frames, None)
        if item is None:
            return False
        data = item if isinstance(item, bytes | bytearray) else encode_frame(item, self.protocol)
        step = self.transfer_size or len(data) or 1
        self._transfers.extend(bytes(data[i:i + step]) for i in range(0, len(data), step))
        self.frames_sent += 1
        return True


class FakeUsb(UsbApi):
    """The pyusb module functions over a list of fake devices."""

    def __init__(self, devices: Iterable[Any] = ()) -> None:
        self.devices = list(devices)

    def find(self, vendor: int) -> list[Any]:
        return [d for d in self.devices if d.idVendor == vendor and not getattr(d, "gone", False)]

    def claim_interface(self, device: Any, interface: int) -> None:
        device._check()
        device.claimed.add(interface)

    def release_interface(self, device: Any, interface: int) -> None:
        device._check()
        device.claimed.discard(interface)

    def dispose_resources(self, device: Any) -> None:
        device.disposed = True

    def get_string(self, device: Any, index: int) -> str | None:
        device._check()
        return device.strings.get(index)


class OtherUsbDevice:
    """A non-camera NaturalPoint device (a TrackIR, by default) for listing tests."""

    def __init__(self, product_id: int = 0x0157, bus: int = 2, address: int = 1) -> None:
        self.idVendor, self.idProduct, self.bus, self.address = VENDOR_ID, product_id, bus, address
