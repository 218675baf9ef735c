"""The V100 as a :class:`~openmocap.cameras.base.Camera`: frames of stripes, not images."""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np

from openmocap.cameras.base import Camera
from openmocap.cameras.v100.device import V100Config, V100Device
from openmocap.cameras.v100.transport import UsbApi, UsbTransport, device_label, find_devices
from openmocap.errors import InputError
from openmocap.settings import DetectionSettings
from openmocap.tracking.threshold import blobs_from_runs
from openmocap.types import Frame, POIs


def paint_runs(runs: np.ndarray, size: tuple[int, int], value: int = 255) -> np.ndarray:
    """``(h, w)`` uint8 image: ``value`` over ``runs`` ``(n, 3)`` ``[row, x_start, x_end)``,
    0 elsewhere; ``size`` is (width, height)."""
    width, height = size
    image = np.zeros((height, width), dtype=np.uint8)
    runs = np.asarray(runs, dtype=np.int64).reshape(-1, 3)
    if len(runs):
        length = runs[:, 2] - runs[:, 1]
        first = np.cumsum(length) - length
        run_of_pixel = np.repeat(np.arange(len(runs)), length)
        flat = (runs[run_of_pixel, 0] * width + runs[run_of_pixel, 1]
                + np.arange(int(length.sum())) - first[run_of_pixel])
        image.reshape(-1)[flat] = value
    return image


class StripeFrame(Frame):
    """A frame that arrived as stripes: :attr:`runs` are what the camera measured.

    ``runs`` is ``(n, 3)`` int32 ``[row, x_start, x_end)`` in raster order;
    :attr:`image` is painted from them (``paint_value`` over the runs, 0
    elsewhere) the first time something asks for it, so a consumer that
    takes runs (:func:`detect_stripes`) never pays for it.
    """

    def __init__(self, camera: str, index: int, timestamp: float, runs: np.ndarray,
                 size: tuple[int, int], paint_value: int = 255) -> None:
        for name, value in (("camera", camera), ("index", index), ("timestamp", timestamp),
                            ("runs", runs), ("size", size), ("paint_value", paint_value),
                            ("_image", None)):
            object.__setattr__(self, name, value)

    @property
    def image(self) -> np.ndarray:  # type: ignore[override]
        if self._image is None:
            object.__setattr__(self, "_image", paint_runs(self.runs, self.size, self.paint_value))
        return self._image

    def __repr__(self) -> str:
        return (f"StripeFrame(camera={self.camera!r}, index={self.index}, "
                f"timestamp={self.timestamp:.4f}, runs={len(self.runs)})")


def detect_stripes(frame: StripeFrame, settings: DetectionSettings | None = None) -> POIs:
    """The POIs of a stripe frame, from its runs (connected components over runs, no image).

    Stripes carry no intensity, so the centroid is the binary one whatever
    ``settings.centroid`` says; the area limits are ``settings``'.
    """
    settings = settings or DetectionSettings()
    low, high = settings.area_limits(*frame.size)
    return blobs_from_runs(frame.runs, centroid="binary", min_area=low, max_area=high)


class V100Camera(Camera):
    """An OptiTrack V100 in stripe mode.

    Frame ``index`` counts the camera's frames from 0 (a frame damaged in
    transit is skipped but still counted, so indices show the gap);
    ``timestamp`` is seconds since ``epoch`` (a ``time.perf_counter()`` value
    shared by the rig; default :meth:`open`'s time). With ``smooth`` (the
    default) it is the arrival time with the computer's delays taken out:
    frame ``k`` is dated ``k / rate`` after a base that follows the earliest
    arrivals, rising at most ``slew`` (in s/s, 2000 ppm) when the camera runs
    slower than its nominal rate, so a read that a busy computer served late
    does not move the frame into the next slot. Otherwise it is the raw
    arrival, frames that ended in one transfer dated one period apart
    before it. :meth:`grab` raises
    :class:`~openmocap.cameras.v100.transport.DeviceGone` when the camera is
    unplugged and :class:`~openmocap.cameras.v100.device.StreamStalled` when it
    stops sending.
    """

    def __init__(self, device: V100Device, name: str = "cam0", *,
                 epoch: float | None = None, threshold: int | None = None,
                 exposure: int | None = None, ir_leds: bool | None = None,
                 smooth: bool = True, slew: float = 0.002) -> None:
        self.device = device
        self.name = name
        self.config = device.config
        self.size = self.config.size
        self.rate = self.config.rate
        self.epoch = epoch
        self._settings = {"threshold": threshold, "exposure": exposure, "ir_leds": ir_leds}
        self._pending: deque[StripeFrame] = deque()
        self._index = 0
        self.corrupt = 0
        self.smooth = smooth
        self.slew = slew
        self._base: float | None = None

    @property
    def serial(self) -> int | None:
        return None if self.device.info is None else self.device.info.serial

    @property
    def label(self) -> str:
        return f"{self.name} ({self.device.label}, serial {self.serial})"

    def open(self) -> None:
        """Open, probe, configure and start the camera."""
        if self.device.state == "closed":
            self.device.open()
        if self.device.state == "open":
            self.device.probe()
        self.size, self.rate = self.device.size, self.device.rate
        self.device.configure(**self._settings)
        self.device.start()
        self._pending.clear()
        self._index = 0
        self._base = None
        if self.epoch is None:
            self.epoch = time.perf_counter()

    def close(self) -> None:
        self.device.close()

    def grab(self) -> StripeFrame | None:
        """The next frame, blocking until the camera sends one."""
        if self.device.state != "streaming" and not self._pending:
            self.open()
        while not self._pending:
            parsed, arrival = self.device.read_frames()
            at = arrival - (self.epoch or 0.0)
            count = len(parsed)
            for k, frame in enumerate(parsed):
                index = self._index
                self._index += 1
                if frame.corrupt:
                    self.corrupt += 1
                    continue
                stamp = self._date(index, at - (count - 1 - k) / self.rate)
                self._pending.append(StripeFrame(self.name, index, stamp, frame.runs,
                                                 self.size, self.config.paint_value))
        return self._pending.popleft()

    def _date(self, index: int, arrival: float) -> float:
        """Frame ``index``'s timestamp from its arrival (see the class docstring)."""
        if not self.smooth:
            return arrival
        period = 1.0 / self.rate
        offset = arrival - index * period
        if self._base is None or offset < self._base:
            self._base = offset
        else:
            self._base = min(offset, self._base + self.slew * period)
        return self._base + index * period


def open_v100_cameras(count: int | None = None, config: V100Config | None = None, *,
                      api: UsbApi | None = None, epoch: float | None = None,
                      names: list[str] | None = None, **settings: Any) -> list[V100Camera]:
    """Find, open and probe the V100s on USB, named ``cam0``... in serial-number order.

    ``count`` takes the first ``count`` (all by default); raises InputError
    when there are fewer. The cameras are probed but not streaming:
    :meth:`V100Camera.open` (or the first grab) starts them.
    """
    config = config or V100Config()
    found = find_devices(config.product_ids, api=api)
    wanted = len(found) if count is None else count
    ids = ("any but the known head trackers" if config.product_ids is None
           else ", ".join(f"0x{p:04x}" for p in config.product_ids))
    if len(found) < max(wanted, 1):
        raise InputError("v100", f"found {len(found)} NaturalPoint camera(s) on USB, need "
                                 f"{max(wanted, 1)} (vendor 0x131d, product ids: {ids}; try "
                                 "'openmocap v100-probe')")
    devices: list[V100Device] = []
    try:
        for usb_device in found:
            transport = UsbTransport(usb_device, configuration=config.configuration,
                                     interface=config.interface,
                                     out_endpoint=config.out_endpoint,
                                     in_endpoint=config.in_endpoint, api=api)
            device = V100Device(transport, config)
            devices.append(device)
            try:
                device.open()
                device.probe()
            except OSError as err:
                raise InputError(device_label(usb_device), f"cannot open: {err}") from None
    except BaseException:
        for device in devices:
            device.close()
        raise
    devices.sort(key=lambda d: (d.info.serial is None, d.info.serial or 0))  # type: ignore[union-attr]
    for device in devices[wanted:]:
        device.close()
    names = names or [f"cam{k}" for k in range(wanted)]
    return [V100Camera(device, name, epoch=epoch, **settings)
            for device, name in zip(devices[:wanted], names, strict=True)]
