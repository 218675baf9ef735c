"""The V100's USB protocol, as far as it is known: command bytes and the stripe stream.

No public document describes the FLEX:V100's own protocol. What is here is the
command set its relatives share (OptiTrack C120, TrackIR 2-5, SmartNav 3/4),
as reverse-engineered by public drivers (``docs/V100-USB.md`` in the shared
folder). Every value that no V100 has confirmed is a field of
:class:`ProtocolConfig` (or :class:`~openmocap.cameras.v100.device.V100Config`),
marked UNVERIFIED, so that it can be changed without editing code on the day
a camera is plugged in.

Everything here is pure: functions that build commands and parse replies, and
:class:`StripeParser`, which turns the bulk-IN byte stream into frames of
stripes.

The stripe stream (C120 / TrackIR 2-4 style, message type 0x1C)::

    message  = [length][0x1C] stripe*        length counts the 2 header bytes, <= 0x3E
    stripe   = [vline][hstart][hstop][flags]  flags carry bit 8/9 of the values
    a full (0x3E-byte) message is followed by 2 filler bytes (64-byte USB packets)
    a frame ends at an all-zero stripe, or where vline falls below the previous stripe's
    a message starting with 0xEF is padding (skipped to the end of its USB packet)

A stripe is the run of pixels ``hstart..hstop`` (inclusive) of image row
``vline`` that passed the camera's hardware threshold. Runs here are
``[row, x_start, x_end]`` with ``x_end`` exclusive, as
:func:`openmocap.tracking.threshold.blobs_from_runs` takes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

VENDOR_ID = 0x131D
"""NaturalPoint's USB vendor id (every NaturalPoint device; confirmed by public drivers)."""

KNOWN_PRODUCTS: dict[int, str] = {
    0x0125: "OptiTrack camera (probably C120)",
    0x0150: "TrackIR 2",
    0x0155: "TrackIR 3",
    0x0156: "TrackIR 4",
    0x0157: "TrackIR 5",
    0x0158: "TrackIR 5 v2",
    0x0159: "TrackIR 5 v3",
    0x0105: "SmartNav 3",
    0x0106: "SmartNav 4",
}
"""Product ids of the V100's relatives. The V100's own id is not published."""

NOT_CAMERAS = frozenset({0x0150, 0x0155, 0x0156, 0x0157, 0x0158, 0x0159, 0x0105, 0x0106})
"""Head trackers and pointers: never taken for a V100 unless named explicitly."""

LED_RED, LED_GREEN, LED_BLUE, LED_IR = 0x10, 0x20, 0x40, 0x80
"""Bits of the LED command; LED_BLUE is the case LED, LED_IR the IR ring (relatives' layout)."""

VIDEO_OFF = bytes((0x14, 0x01))
"""Video off; the relatives also use it as a reset."""
VIDEO_ON = bytes((0x14, 0x00))
START = bytes((0x12,))
"""Start streaming (also flushes the device's FIFO)."""
STOP = bytes((0x13,))
INFO = bytes((0x17,))
"""Device-info request; the reply has byte[1] = 0x40."""
STATUS = bytes((0x1D,))
"""Status request; the reply is ``07 20 ?? fw_loaded ck_hi ck_lo cfg``."""


def _byte(value: int, what: str) -> int:
    value = int(value)
    if not 0 <= value <= 0xFF:
        raise ValueError(f"{what} must be a byte (0-255), got {value}")
    return value


def led_command(value: int, mask: int) -> bytes:
    """``10 value mask``: the LEDs in ``mask`` take their bit in ``value`` (1 = on)."""
    return bytes((0x10, _byte(value, "value"), _byte(mask, "mask")))


def set_leds(*, ir: bool | None = None, red: bool | None = None, green: bool | None = None,
             blue: bool | None = None) -> bytes:
    """The LED command that switches the named LEDs and leaves the others alone."""
    value = mask = 0
    for state, bit in ((ir, LED_IR), (red, LED_RED), (green, LED_GREEN), (blue, LED_BLUE)):
        if state is not None:
            mask |= bit
            value |= bit if state else 0
    return led_command(value, mask)


def threshold_command(value: int, low: int = 30, high: int = 253) -> bytes:
    """``15 thr 01 00``: the hardware threshold, clamped to ``low..high`` (relatives: 30-253)."""
    return bytes((0x15, min(max(int(value), low), high), 0x01, 0x00))


def register_command(register: int, a: int, b: int, c: int) -> bytes:
    """``19 reg a b c``: a register write (newer relatives: reg 0x03 video mode, 0x09 IR LED)."""
    return bytes((0x19, *(_byte(v, "register byte") for v in (register, a, b, c))))


def imager_command(device: int, register: int, value: int) -> bytes:
    """``23 dev reg val 00 00``: an imager register write (TrackIR 5's exposure)."""
    return bytes((0x23, _byte(device, "device"), _byte(register, "register"),
                  _byte(value, "value"), 0x00, 0x00))


@dataclass(frozen=True)
class ProtocolConfig:
    """Wire-format values taken from the V100's relatives. All UNVERIFIED on a V100."""

    message_type: int = 0x1C
    """Type byte of a stripe message (C120, TrackIR 2/3/4)."""
    max_message: int = 0x3E
    """Longest message, header included (62 bytes, then ``filler`` bytes to 64)."""
    filler: int = 2
    """Filler bytes after a full-length message."""
    packet_size: int = 64
    """USB packet size: padding and corrupt data are skipped to the next packet boundary."""
    padding_marker: int = 0xEF
    """A message starting with this byte is padding."""
    nop_type: int = 0x7E
    """A message of this type carries no stripes (TrackIR's "nop")."""
    vline_bit8: int = 0x20
    hstart_bit8: int = 0x80
    hstop_bit8: int = 0x40
    hstart_bit9: int = 0x10
    hstop_bit9: int = 0x08
    """Flag bits holding bit 8/9 of vline, hstart and hstop (TrackIR 4's layout; 0 = absent)."""
    hstop_inclusive: bool = True
    """``hstop`` is the run's last pixel (TrackIR drivers count ``hstop - hstart + 1`` pixels)."""
    end_on_zero_stripe: bool = True
    end_on_vline_decrease: bool = True
    threshold_range: tuple[int, int] = (30, 253)
    exposure_range: tuple[int, int] = (1, 480)
    """From NaturalPoint's SDK headers for the V100:R1 (not checked on the wire)."""
    exposure_device: int = 0x42
    exposure_registers: tuple[int, int] = (0x08, 0x10)
    """TrackIR 5 writes exposure as ``23 42 08 hi 00 00`` then ``23 42 10 lo 00 00``."""
    info_marker: int = 0x40
    """byte[1] of the device-info reply."""
    status_header: tuple[int, int] = (0x07, 0x20)
    info_serial: tuple[int, int] = (5, 7)
    info_rate: int = 10
    info_width: tuple[int, int] = (11, 13)
    info_height: tuple[int, int] = (13, 15)
    info_threshold: int = 15
    """Byte offsets in the device-info reply (inferred from relatives' canned replies)."""
    filler_bytes: bytes = field(default=bytes((0x7F, 0x5F)))
    """What the encoder writes as filler (the C120 sends 7f 5f or ff bd; the parser ignores it)."""

    @property
    def stripes_per_message(self) -> int:
        return (self.max_message - 2) // 4

    @property
    def limits(self) -> tuple[int, int, int]:
        """Largest vline, hstart and hstop the stripe layout can carry."""
        return (0xFF | (0x100 if self.vline_bit8 else 0),
                0xFF | (0x100 if self.hstart_bit8 else 0) | (0x200 if self.hstart_bit9 else 0),
                0xFF | (0x100 if self.hstop_bit8 else 0) | (0x200 if self.hstop_bit9 else 0))


DEFAULT = ProtocolConfig()


def exposure_commands(value: int, config: ProtocolConfig = DEFAULT) -> list[bytes]:
    """Imager writes that set the exposure, clamped to ``config.exposure_range``.

    UNVERIFIED: the form is TrackIR 5's (high byte, then low byte, to two
    registers of imager 0x42); the V100's is unknown.
    """
    low, high = config.exposure_range
    value = min(max(int(value), low), high)
    reg_high, reg_low = config.exposure_registers
    return [imager_command(config.exposure_device, reg_high, value >> 8),
            imager_command(config.exposure_device, reg_low, value & 0xFF)]


@dataclass(frozen=True)
class DeviceInfo:
    """What the device-info reply says. Fields a short reply lacks are None."""

    serial: int | None
    rate: float | None
    width: int | None
    height: int | None
    threshold: int | None
    raw: bytes

    @property
    def size(self) -> tuple[int, int] | None:
        if self.width and self.height:
            return self.width, self.height
        return None


@dataclass(frozen=True)
class DeviceStatus:
    """The status reply: firmware loaded, its checksum, a configuration flag."""

    firmware_loaded: bool
    checksum: int
    config: int
    raw: bytes


def is_info_reply(data: bytes, config: ProtocolConfig = DEFAULT) -> bool:
    return len(data) > 2 and data[1] == config.info_marker


def is_status_reply(data: bytes, config: ProtocolConfig = DEFAULT) -> bool:
    return len(data) >= 7 and (data[0], data[1]) == config.status_header


def _big_endian(data: bytes, span: tuple[int, int]) -> int | None:
    start, stop = span
    if len(data) < stop:
        return None
    return int.from_bytes(data[start:stop], "big")


def parse_info(data: bytes, config: ProtocolConfig = DEFAULT) -> DeviceInfo:
    """The device-info reply; raises ValueError if ``data`` is not one."""
    data = bytes(data)
    if not is_info_reply(data, config):
        raise ValueError(f"not a device-info reply (byte[1] != 0x{config.info_marker:02X}): "
                         f"{data[:16].hex(' ')}")
    rate = data[config.info_rate] if len(data) > config.info_rate else None
    threshold = data[config.info_threshold] if len(data) > config.info_threshold else None
    return DeviceInfo(
        serial=_big_endian(data, config.info_serial),
        rate=float(rate) if rate else None,
        width=_big_endian(data, config.info_width) or None,
        height=_big_endian(data, config.info_height) or None,
        threshold=threshold,
        raw=data,
    )


def parse_status(data: bytes, config: ProtocolConfig = DEFAULT) -> DeviceStatus:
    """The 7-byte status reply; raises ValueError if ``data`` is not one."""
    data = bytes(data)
    if not is_status_reply(data, config):
        raise ValueError(f"not a status reply (expected {config.status_header[0]:02x} "
                         f"{config.status_header[1]:02x} ...): {data[:16].hex(' ')}")
    return DeviceStatus(data[3] == 1, (data[4] << 8) | data[5], data[6], data)


def decode_stripes(payload: bytes | np.ndarray,
                   config: ProtocolConfig = DEFAULT) -> np.ndarray:
    """4-byte stripes -> ``(k, 4)`` int64 ``[vline, hstart, hstop, flags]`` (high bits applied).

    ``payload`` holds a whole number of stripes.
    """
    raw = np.frombuffer(bytes(payload), dtype=np.uint8).reshape(-1, 4).astype(np.int64)
    flags = raw[:, 3]
    out = raw.copy()

    def bit(mask: int, value: int) -> np.ndarray:
        return np.where(flags & mask, value, 0) if mask else 0

    out[:, 0] |= bit(config.vline_bit8, 0x100)
    out[:, 1] |= bit(config.hstart_bit8, 0x100) | bit(config.hstart_bit9, 0x200)
    out[:, 2] |= bit(config.hstop_bit8, 0x100) | bit(config.hstop_bit9, 0x200)
    return out


def stripes_to_runs(stripes: np.ndarray,
                    config: ProtocolConfig = DEFAULT) -> np.ndarray:
    """``(k, >=3)`` ``[vline, hstart, hstop, ...]`` -> ``(k, 3)`` int32 runs
    ``[row, x_start, x_end)``."""
    runs = np.asarray(stripes, dtype=np.int64)[:, :3].copy()
    if config.hstop_inclusive:
        runs[:, 2] += 1
    return runs.astype(np.int32)


def encode_stripes(runs: np.ndarray, config: ProtocolConfig = DEFAULT) -> bytes:
    """Runs ``(n, 3)`` ``[row, x_start, x_end)`` -> their 4-byte stripes, in the given order.

    Raises ValueError for a value the layout cannot carry, an empty run, or
    the one run that encodes as the all-zero end-of-frame stripe.
    """
    runs = np.asarray(runs, dtype=np.int64).reshape(-1, 3)
    vline, hstart = runs[:, 0], runs[:, 1]
    hstop = runs[:, 2] - (1 if config.hstop_inclusive else 0)
    if len(runs) and (runs[:, 2] <= hstart).any():
        raise ValueError("runs must have x_end > x_start")
    top = config.limits
    for values, limit, what in ((vline, top[0], "row"), (hstart, top[1], "x_start"),
                                (hstop, top[2], "x_end")):
        if len(values) and (values.min() < 0 or values.max() > limit):
            raise ValueError(f"{what} outside 0..{limit}, which this stripe layout can carry")
    flags = np.zeros(len(runs), dtype=np.int64)
    for values, bit_value, mask in ((vline, 0x100, config.vline_bit8),
                                    (hstart, 0x100, config.hstart_bit8),
                                    (hstart, 0x200, config.hstart_bit9),
                                    (hstop, 0x100, config.hstop_bit8),
                                    (hstop, 0x200, config.hstop_bit9)):
        flags |= np.where(values & bit_value, mask, 0)
    out = np.stack((vline & 0xFF, hstart & 0xFF, hstop & 0xFF, flags), axis=1).astype(np.uint8)
    if (~out.any(axis=1)).any():
        raise ValueError("a one-pixel run at row 0, column 0 encodes as the end-of-frame stripe")
    return out.tobytes()


def encode_frame(runs: np.ndarray, config: ProtocolConfig = DEFAULT) -> bytes:
    """One frame as the camera would send it: stripe messages in raster order, the last
    ending with the all-zero stripe, each full message followed by the filler."""
    runs = np.asarray(runs, dtype=np.int64).reshape(-1, 3)
    runs = runs[np.lexsort((runs[:, 1], runs[:, 0]))]
    stripes = encode_stripes(runs, config) + bytes(4)
    per = config.stripes_per_message * 4
    out = bytearray()
    for start in range(0, len(stripes), per):
        body = stripes[start:start + per]
        out += bytes((len(body) + 2, config.message_type)) + body
        if len(body) + 2 == config.max_message:
            out += config.filler_bytes[:config.filler].ljust(config.filler, b"\0")
    return bytes(out)


@dataclass
class ParsedFrame:
    """One frame from the stream: its runs, and whether damaged data fell inside it."""

    runs: np.ndarray
    corrupt: bool = False
    problem: str = ""


@dataclass
class ParserStats:
    bytes: int = 0
    messages: int = 0
    padding: int = 0
    corrupt: int = 0
    frames: int = 0
    corrupt_frames: int = 0


class StripeParser:
    """Bulk-IN transfers -> frames of stripes, keeping state across transfers.

    Feed each transfer as it arrives (:meth:`feed`); it returns the frames that
    ended in it. A message split across transfers is put together again; a
    frame's messages may span any number of transfers. Damaged data (an
    unknown message type, an impossible length, a stripe ending before it
    starts or outside ``size``, overlapping stripes) is counted in
    :attr:`stats`, skipped to the next USB packet boundary, and marks the
    frame it falls in as ``corrupt``: that frame is still returned, flagged,
    so that frame counting stays right.
    """

    def __init__(self, config: ProtocolConfig = DEFAULT,
                 size: tuple[int, int] | None = None) -> None:
        self.config = config
        self.size = size
        self.stats = ParserStats()
        self.reset()

    def reset(self) -> None:
        """Forget any partial message and frame (after a restart or a lost device)."""
        self._leftover = b""
        self._skip = 0
        self._stripes: list[np.ndarray] = []
        self._last_vline = -1
        self._corrupt = ""

    @property
    def in_frame(self) -> bool:
        """Whether a frame has started and not ended."""
        return bool(self._stripes) or bool(self._corrupt) or bool(self._leftover)

    def feed(self, data: bytes) -> list[ParsedFrame]:
        cfg = self.config
        data = bytes(data)
        self.stats.bytes += len(data)
        if self._skip:
            skipped = min(self._skip, len(data))
            data, self._skip = data[skipped:], self._skip - skipped
        base = len(self._leftover)
        buf = self._leftover + data
        self._leftover = b""
        frames: list[ParsedFrame] = []
        p = 0
        while p < len(buf):
            if buf[p] == cfg.padding_marker:
                self.stats.padding += 1
                p = self._next_packet(p, base)
                continue
            if len(buf) - p < 2:
                self._leftover = buf[p:]
                break
            length, kind = buf[p], buf[p + 1]
            if kind == cfg.nop_type:
                self.stats.padding += 1
                p = self._next_packet(p, base)
                continue
            if kind != cfg.message_type or not 2 <= length <= cfg.max_message or (length - 2) % 4:
                self._damage(f"bad message header {buf[p]:02x} {buf[p + 1]:02x}")
                p = self._next_packet(p, base)
                continue
            if len(buf) - p < length:
                self._leftover = buf[p:]
                break
            self.stats.messages += 1
            frames += self._stripes_in(buf[p + 2:p + length])
            p += length
            if length == cfg.max_message:
                rest = len(buf) - p
                if rest < cfg.filler:
                    self._skip = cfg.filler - rest
                p += cfg.filler
        return frames

    def _next_packet(self, p: int, base: int) -> int:
        """Position of the next USB packet boundary after ``p`` (packets count from ``base``)."""
        if p < base:
            return base
        size = self.config.packet_size
        return base + ((p - base) // size + 1) * size

    def _damage(self, problem: str) -> None:
        self.stats.corrupt += 1
        if not self._corrupt:
            self._corrupt = problem

    def _stripes_in(self, payload: bytes) -> list[ParsedFrame]:
        cfg = self.config
        stripes = decode_stripes(payload, cfg)
        raw_zero = ~np.frombuffer(payload, dtype=np.uint8).reshape(-1, 4).any(axis=1)
        frames: list[ParsedFrame] = []
        start = 0
        ends = np.zeros(len(stripes), dtype=bool)  # frame ends before stripe i
        if cfg.end_on_vline_decrease and len(stripes):
            previous = np.concatenate(([self._last_vline], stripes[:-1, 0]))
            ends = (stripes[:, 0] < previous) & ~raw_zero
            # A zero stripe's successor starts a frame anyway; no decrease test across it.
            ends[1:] &= ~raw_zero[:-1]
        for i in range(len(stripes)):
            if ends[i]:
                frames.append(self._finish(stripes[start:i]))
                start = i
            if raw_zero[i] and cfg.end_on_zero_stripe:
                frames.append(self._finish(stripes[start:i]))
                start = i + 1
        if start < len(stripes):
            self._stripes.append(stripes[start:])
            self._last_vline = int(stripes[-1, 0])
        return frames

    def _finish(self, tail: np.ndarray) -> ParsedFrame:
        stripes = np.concatenate([*self._stripes, tail]) if self._stripes else tail
        problem = self._corrupt
        self._stripes, self._corrupt, self._last_vline = [], "", -1
        runs = stripes_to_runs(stripes.reshape(-1, 4), self.config)
        problem = problem or _check_runs(runs, self.size)
        self.stats.frames += 1
        if problem:
            self.stats.corrupt_frames += 1
            return ParsedFrame(np.empty((0, 3), dtype=np.int32), True, problem)
        return ParsedFrame(runs)


def _check_runs(runs: np.ndarray, size: tuple[int, int] | None) -> str:
    """What is wrong with a frame's runs, or ``""``."""
    if len(runs) == 0:
        return ""
    if (runs[:, 2] <= runs[:, 1]).any():
        return "a stripe ends before it starts"
    if size is not None and (runs[:, 0].max() >= size[1] or runs[:, 2].max() > size[0]):
        return f"a stripe falls outside the {size[0]}x{size[1]} image"
    key = runs[:, 0].astype(np.int64) << 16 | runs[:, 1]
    order = np.argsort(key, kind="stable")
    ordered = runs[order]
    same_row = ordered[1:, 0] == ordered[:-1, 0]
    if (same_row & (ordered[1:, 1] < ordered[:-1, 2])).any():
        return "stripes overlap"
    return ""
