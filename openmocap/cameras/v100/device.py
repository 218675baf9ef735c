"""One V100's state: probe, configure, stream, stop (over a :class:`UsbTransport`).

Every value that no V100 has confirmed lives in :class:`V100Config`, marked
UNVERIFIED, and loads from a TOML file (``--v100-config``) so that it can be
changed on the day a camera is plugged in.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from openmocap.cameras.v100 import protocol
from openmocap.cameras.v100.protocol import (
    DeviceInfo,
    DeviceStatus,
    ParsedFrame,
    ProtocolConfig,
    StripeParser,
)
from openmocap.cameras.v100.transport import (
    DeviceGone,
    TransportError,
    TransportTimeout,
    UsbTransport,
)
from openmocap.errors import InputError
from openmocap.toml_file import read_toml


def _bytes(text: str | bytes | list[int]) -> bytes:
    if isinstance(text, bytes):
        return text
    if isinstance(text, list):
        return bytes(text)
    return bytes.fromhex(text)


@dataclass
class V100Config:
    """How to drive a V100. Every field is UNVERIFIED on a real V100 unless it says otherwise;
    the defaults are the relatives' values (``docs/V100-USB.md``)."""

    product_ids: tuple[int, ...] | None = None
    """USB product ids to take for a V100; None: any NaturalPoint product but the known
    head trackers and pointers (the V100's id is not published)."""
    configuration: int = 1
    interface: int = 0
    out_endpoint: int | None = None
    in_endpoint: int | None = None
    """Endpoint addresses; None: the first bulk OUT / IN endpoints of the descriptors."""
    read_size: int = 16384
    read_timeout_ms: int = 1000
    write_timeout_ms: int = 1000
    reply_timeout_ms: int = 500
    reply_attempts: int = 3
    """Times a request is sent before giving up on its reply."""
    flush_reads: int = 8
    """Reads (at ``flush_timeout_ms``) that drain stale input before probing; the relatives
    send a 6-byte packet right after power-up."""
    flush_timeout_ms: int = 50
    lost_after_timeouts: int = 3
    """Consecutive read timeouts while streaming before the camera counts as lost."""
    size: tuple[int, int] = (640, 480)
    rate: float = 100.0
    """Used when the device-info reply does not say (the SDK headers give the V100:R1
    640x480 at 100 Hz: confirmed for the camera, not for the reply's layout)."""
    threshold: int | None = None
    """Hardware threshold; None: the device's default from the info reply, else 150."""
    exposure: int | None = None
    """Exposure (SDK range 1-480); None sends no exposure command (its form is TrackIR 5's)."""
    ir_leds: bool = True
    probe_commands: tuple[bytes, ...] = (protocol.VIDEO_OFF, protocol.led_command(0x00, 0x80),
                                         protocol.led_command(0x00, 0x20))
    """Sent before the info request (the C120's start-up: video off, IR off, green off)."""
    start_commands: tuple[bytes, ...] = (protocol.VIDEO_ON, protocol.START)
    """Sent after configuring, to stream (C120: ``14 00``, ``12``)."""
    stop_commands: tuple[bytes, ...] = (protocol.VIDEO_OFF, protocol.STOP,
                                        protocol.led_command(0x00, 0xF0))
    paint_value: int = 255
    """Pixel value of stripes when a frame is painted into an image."""
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "v100 config") -> V100Config:
        """Fields from a dict (TOML): byte sequences as hex strings (``"14 01"``) or int lists;
        the ``[protocol]`` table sets :class:`ProtocolConfig` fields."""
        config = cls()
        known = {f.name: f for f in dataclasses.fields(cls)}
        for key, value in data.items():
            if key not in known:
                raise InputError(where, f"unknown V100 setting {key!r} (known: "
                                        f"{', '.join(known)})")
            try:
                if key == "protocol":
                    value = _protocol_from_dict(value, where)
                elif key.endswith("_commands"):
                    value = tuple(_bytes(v) for v in value)
                elif key in ("size", "product_ids") and value is not None:
                    value = tuple(_count(v, key) for v in value)
                    if key == "size" and (len(value) != 2 or 0 in value):
                        raise ValueError("size must be [width, height], positive pixels")
                elif key == "rate":
                    value = float(value)
                    if not 0 < value < float("inf"):
                        raise ValueError("rate must be a positive number of frames per second")
                elif isinstance(getattr(config, key), bool):
                    if not isinstance(value, bool):
                        raise ValueError(f"{key} must be true or false")
                else:  # the other fields are counts, byte values, milliseconds
                    value = _count(value, key)
            except (TypeError, ValueError, OverflowError) as err:
                raise InputError(where, f"bad value for {key}: {err}") from None
            setattr(config, key, value)
        return config

    @classmethod
    def load(cls, path: str | Path) -> V100Config:
        path = Path(path)
        return cls.from_dict(read_toml(path, "V100 config file"), str(path))


def _protocol_from_dict(data: dict[str, Any], where: str) -> ProtocolConfig:
    if not isinstance(data, dict):
        raise ValueError("[protocol] must be a table")
    known = {f.name for f in dataclasses.fields(ProtocolConfig)}
    unknown = [k for k in data if k not in known]
    if unknown:
        raise InputError(where, f"unknown protocol setting {unknown[0]!r}")
    default = ProtocolConfig()
    values: dict[str, Any] = {}
    for key, value in data.items():
        current = getattr(default, key)
        if key == "filler_bytes":
            values[key] = _bytes(value)
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise ValueError(f"protocol.{key} must be true or false")
            values[key] = value
        elif isinstance(current, tuple):
            if not isinstance(value, list) or len(value) != len(current):
                raise ValueError(f"protocol.{key} must be a list of {len(current)} numbers")
            values[key] = tuple(_count(v, f"protocol.{key}") for v in value)
        else:
            values[key] = _count(value, f"protocol.{key}")
    config = ProtocolConfig(**values)
    if not (6 <= config.max_message <= 0xFF and config.packet_size >= 1):
        raise ValueError("protocol.max_message must be 6-255 bytes, packet_size at least 1")
    return config


def _count(value: Any, what: str) -> int:
    """A whole number >= 0 from TOML (not a bool, a float or a string)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{what} must be a whole number >= 0, got {value!r}")
    return value


class StreamStalled(TransportTimeout):
    """The camera stopped sending while streaming."""


DEFAULT_THRESHOLD = 150


class V100Device:
    """Probe, configure, stream and stop one camera.

    States: ``closed`` -> :meth:`open` -> ``open`` -> :meth:`probe` -> ``ready``
    -> :meth:`start` -> ``streaming`` -> :meth:`stop` -> ``ready``; :meth:`close`
    from any state. A lost device puts it in ``gone``, where only
    :meth:`stop` and :meth:`close` are allowed (and do nothing on the wire).
    """

    def __init__(self, transport: UsbTransport, config: V100Config | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.transport = transport
        self.config = config or V100Config()
        self.clock = clock
        self.state = "closed"
        self.info: DeviceInfo | None = None
        self.status: DeviceStatus | None = None
        self.threshold: int | None = None
        self.parser = StripeParser(self.config.protocol)
        self.timeouts = 0
        self.stale_bytes = 0
        self._consecutive_timeouts = 0

    @property
    def label(self) -> str:
        return self.transport.label

    def _need(self, *states: str) -> None:
        if self.state == "gone":
            raise DeviceGone(f"{self.label}: the device is gone")
        if self.state not in states:
            raise RuntimeError(f"{self.label}: cannot do that while {self.state} "
                               f"(needs {' or '.join(states)})")

    def _write(self, command: bytes) -> None:
        try:
            self.transport.write(command, self.config.write_timeout_ms)
        except DeviceGone:
            self.state = "gone"
            raise

    def _read(self, timeout_ms: int) -> bytes | None:
        try:
            return self.transport.read(self.config.read_size, timeout_ms)
        except TransportTimeout:
            return None
        except DeviceGone:
            self.state = "gone"
            raise

    def open(self) -> None:
        self._need("closed")
        try:
            self.transport.open()
        except DeviceGone:
            self.state = "gone"
            raise
        self.state = "open"

    def flush(self) -> int:
        """Drain stale input; returns the bytes discarded."""
        discarded = 0
        for _ in range(self.config.flush_reads):
            data = self._read(self.config.flush_timeout_ms)
            if not data:
                break
            discarded += len(data)
        self.stale_bytes += discarded
        return discarded

    def request(self, command: bytes, accept: Callable[[bytes], bool]) -> bytes | None:
        """Send ``command`` and read until a reply ``accept`` takes (None if none came)."""
        cfg = self.config
        for _ in range(cfg.reply_attempts):
            self._write(command)
            for _ in range(8):
                data = self._read(cfg.reply_timeout_ms)
                if data is None:
                    break
                if accept(data):
                    return data
                self.stale_bytes += len(data)
        return None

    def probe(self) -> DeviceInfo:
        """Stop any stream, read the device info and status; raises InputError without a reply."""
        self._need("open", "ready")
        proto = self.config.protocol
        self.flush()
        for command in self.config.probe_commands:
            self._write(command)
        self.flush()
        reply = self.request(protocol.INFO, lambda d: protocol.is_info_reply(d, proto))
        if reply is None:
            raise InputError(self.label, "no reply to the device-info request (17): not a "
                                         "camera of the known family, or another program has it")
        self.info = protocol.parse_info(reply, proto)
        status = self.request(protocol.STATUS, lambda d: protocol.is_status_reply(d, proto))
        self.status = None if status is None else protocol.parse_status(status, proto)
        self.state = "ready"
        return self.info

    def assume_ready(self) -> None:
        """Go on as if probed (bring-up: try the start sequence when the probe had no reply)."""
        self._need("open", "ready")
        self.state = "ready"

    @property
    def size(self) -> tuple[int, int]:
        return (self.info.size if self.info is not None and self.info.size else None) \
            or self.config.size

    @property
    def rate(self) -> float:
        return (self.info.rate if self.info is not None and self.info.rate else None) \
            or self.config.rate

    def configure(self, *, threshold: int | None = None, exposure: int | None = None,
                  ir_leds: bool | None = None) -> None:
        """Set the hardware threshold, exposure and IR ring (None: the config's values)."""
        self._need("ready", "streaming")
        cfg = self.config
        proto = cfg.protocol
        threshold = threshold if threshold is not None else cfg.threshold
        if threshold is None:
            threshold = (self.info.threshold if self.info and self.info.threshold else
                         DEFAULT_THRESHOLD)
        low, high = proto.threshold_range
        self.threshold = min(max(int(threshold), low), high)
        self._write(protocol.threshold_command(threshold, low, high))
        exposure = exposure if exposure is not None else cfg.exposure
        if exposure is not None:
            for command in protocol.exposure_commands(exposure, proto):
                self._write(command)
        ir = cfg.ir_leds if ir_leds is None else ir_leds
        self._write(protocol.set_leds(ir=ir))

    def start(self) -> None:
        """Start streaming stripes."""
        self._need("ready")
        self.parser = StripeParser(self.config.protocol, self.size)
        self._consecutive_timeouts = 0
        for command in self.config.start_commands:
            self._write(command)
        self.state = "streaming"

    def read_frames(self) -> tuple[list[ParsedFrame], float]:
        """One bulk-IN transfer's frames and its arrival time (``clock()``), waiting at most
        ``read_timeout_ms``; a timeout gives no frames, ``lost_after_timeouts`` in a row
        raise :class:`StreamStalled`, an unplugged device :class:`DeviceGone`."""
        self._need("streaming")
        data = self._read(self.config.read_timeout_ms)
        arrival = self.clock()
        if data is None:
            self.timeouts += 1
            self._consecutive_timeouts += 1
            if self._consecutive_timeouts >= self.config.lost_after_timeouts:
                raise StreamStalled(f"{self.label}: no data for {self._consecutive_timeouts} "
                                    f"reads of {self.config.read_timeout_ms} ms")
            return [], arrival
        self._consecutive_timeouts = 0
        return self.parser.feed(data), arrival

    def stop(self) -> None:
        """Stop streaming (best effort: a device that is gone is left alone)."""
        if self.state != "streaming":
            return
        try:
            for command in self.config.stop_commands:
                self._write(command)
        except TransportError:
            return  # the device went away while stopping
        self.parser.reset()
        self.state = "ready"

    def close(self) -> None:
        self.stop()
        self.transport.close()
        self.state = "closed"
