"""The V100 driver against the fake device: transport, device state, camera, probe command."""

from __future__ import annotations

import errno
import json
import re
from pathlib import Path

import numpy as np
import pytest
import usb.core

from openmocap.cameras.v100 import protocol as P
from openmocap.cameras.v100 import transport
from openmocap.cameras.v100.camera import (
    StripeFrame,
    V100Camera,
    detect_stripes,
    open_v100_cameras,
    paint_runs,
)
from openmocap.cameras.v100.device import V100Config, V100Device
from openmocap.cameras.v100.fake import (
    FakeEndpoint,
    FakeUsb,
    FakeV100,
    OtherUsbDevice,
    make_info_reply,
    timeout_error,
)
from openmocap.cameras.v100.transport import (
    ByteLog,
    DeviceGone,
    TransportError,
    TransportTimeout,
    UsbTransport,
    describe,
    find_devices,
    read_byte_log,
)
from openmocap.cli import main
from openmocap.errors import InputError
from openmocap.settings import DetectionSettings
from openmocap.tracking.threshold import ThresholdDetector


def device(fake: FakeV100, config: V100Config | None = None, log: ByteLog | None = None
           ) -> V100Device:
    cfg = config or V100Config()
    return V100Device(UsbTransport(fake, api=FakeUsb([fake]), log=log,
                                   in_endpoint=cfg.in_endpoint, out_endpoint=cfg.out_endpoint),
                      cfg)


def blob(row: int, col: int, size: int = 4) -> np.ndarray:
    return np.array([[row + k, col, col + size] for k in range(size)])


# Transport ---------------------------------------------------------------------------


def test_open_detaches_the_kernel_driver_configures_claims_and_finds_endpoints() -> None:
    fake = FakeV100(kernel_driver=True, configured=None, endpoints=(0x01, 0x82))
    usb_api = FakeUsb([fake])
    link = UsbTransport(fake, api=usb_api)
    link.open()
    assert fake.detached == 1 and link.detached and fake.configured == 1
    assert fake.claimed == {0}
    assert (link.out_endpoint, link.in_endpoint) == (0x01, 0x82)  # TrackIR 4/5 layout
    link.close()
    assert fake.claimed == set() and fake.kernel_driver and fake.disposed
    link.close()  # twice is harmless


def test_endpoints_can_be_named_when_the_interface_has_several() -> None:
    fake = FakeV100(endpoints=(0x02, 0x84), extra_endpoints=(FakeEndpoint(0x86),
                                                              FakeEndpoint(0x83, 0x03)))
    link = UsbTransport(fake, api=FakeUsb([fake]), in_endpoint=0x86)  # SmartNav 4's data IN
    link.open()
    assert (link.out_endpoint, link.in_endpoint) == (0x02, 0x86)
    link.close()
    with pytest.raises(InputError, match="no bulk IN endpoint 0x85"):
        UsbTransport(fake, api=FakeUsb([fake]), in_endpoint=0x85).open()


def test_an_interface_without_the_endpoints_is_refused() -> None:
    fake = FakeV100()
    fake.configuration.interfaces[0].endpoints = [FakeEndpoint(0x02)]
    with pytest.raises(InputError, match="no bulk IN endpoint"):
        UsbTransport(fake, api=FakeUsb([fake])).open()
    with pytest.raises(InputError, match="has no interface 1"):
        UsbTransport(FakeV100(), api=FakeUsb(), interface=1).open()


def test_permission_denied_says_to_see_the_udev_rule() -> None:
    class Denied(FakeUsb):
        def claim_interface(self, device: object, interface: int) -> None:
            raise usb.core.USBError("Access denied (insufficient permissions)", -3,
                                    errno.EACCES)

    fake = FakeV100()
    with pytest.raises(InputError, match="udev rule"):
        UsbTransport(fake, api=Denied([fake])).open()
    fake.unplug()
    with pytest.raises(DeviceGone):
        UsbTransport(fake, api=FakeUsb([fake])).open()


def test_transfers_map_pyusb_errors_and_log_every_byte(tmp_path: Path) -> None:
    fake = FakeV100()
    log = ByteLog(tmp_path / "bytes.jsonl")
    link = UsbTransport(fake, api=FakeUsb([fake]), log=log)
    link.open()
    link.write(P.INFO)
    assert link.read() == make_info_reply()
    with pytest.raises(TransportTimeout):
        link.read(timeout_ms=5)
    fake.written.clear()

    class Broken(FakeV100):
        def write(self, endpoint: int, data: bytes, timeout: int | None = None) -> int:
            raise usb.core.USBError("Pipe error", -9, errno.EPIPE)

    broken = Broken()
    other = UsbTransport(broken, api=FakeUsb([broken]), log=log)
    other.open()
    with pytest.raises(TransportError, match="Pipe error"):
        other.write(P.STOP)
    fake.unplug()
    with pytest.raises(DeviceGone):
        link.write(P.STOP)
    with pytest.raises(DeviceGone):
        link.read()
    log.note("done")
    log.close()
    records = read_byte_log(tmp_path / "bytes.jsonl")
    assert [(r["dir"], r.get("data"), r.get("error")) for r in records] == [
        ("out", "17", None), ("in", make_info_reply().hex(" "), None),
        ("in", None, "timeout"), ("out", "13", None), ("out", None, "Pipe error"),
        ("out", "13", None), ("out", None, "gone"), ("in", None, "gone"), ("note", None, None)]
    assert records[1]["bytes"] == make_info_reply()


def test_a_bad_byte_log_line_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text('{"dir": "in", "data": "12"}\n{"dir": "in", "data": "zz"}\n')
    with pytest.raises(InputError, match="bad.jsonl:2"):
        read_byte_log(path)
    with pytest.raises(InputError, match="not found"):
        read_byte_log(tmp_path / "missing.jsonl")


def test_find_devices_takes_cameras_by_vendor_and_product_id() -> None:
    a, b = FakeV100(bus=2, address=9), FakeV100(bus=1, address=3, product_id=0x0125)
    trackir = OtherUsbDevice(0x0157)
    api = FakeUsb([a, trackir, b])
    assert find_devices(api=api) == [b, a]  # bus/address order, no TrackIR
    assert find_devices([0x0125], api=api) == [b]
    assert find_devices([0x0157], api=api) == [trackir]
    assert len(find_devices(api=api, all_products=True)) == 3


def test_no_libusb_is_one_clear_input_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_backend(**kwargs: object) -> None:
        raise usb.core.NoBackendError("No backend available")

    monkeypatch.setattr(usb.core, "find", no_backend)
    with pytest.raises(InputError, match="no libusb backend"):
        transport.UsbApi().find(P.VENDOR_ID)


def test_describe_dumps_descriptors_and_strings() -> None:
    fake = FakeV100(serial=77, extra_endpoints=(FakeEndpoint(0x83, 0x03),))
    text = describe(fake, FakeUsb([fake]))
    assert "131d:01ff unknown NaturalPoint product" in text
    assert "iManufacturer = 'NaturalPoint'" in text and "'000077'" in text
    assert "endpoint 0x02 OUT bulk" in text and "endpoint 0x82 IN bulk" in text
    assert "endpoint 0x83 IN interrupt" in text


# Device state ------------------------------------------------------------------------


def test_probe_sends_the_c120_start_up_and_reads_info_and_status() -> None:
    fake = FakeV100(serial=0x0A0B, power_up=bytes(6))
    dev = device(fake)
    dev.open()
    info = dev.probe()
    assert fake.written == [P.VIDEO_OFF, bytes.fromhex("10 00 80"), bytes.fromhex("10 00 20"),
                            P.INFO, P.STATUS]
    assert info.serial == 0x0A0B and dev.size == (640, 480) and dev.rate == 100.0
    assert dev.status is not None and dev.status.firmware_loaded
    assert dev.stale_bytes == 6  # the power-up packet was drained
    assert dev.state == "ready"


def test_configure_sets_threshold_exposure_and_ir_then_start_and_stop() -> None:
    fake = FakeV100(threshold=120)
    dev = device(fake, V100Config(exposure=300))
    dev.open()
    dev.probe()
    fake.written.clear()
    dev.configure()
    assert fake.written == [bytes.fromhex("15 78 01 00"), bytes.fromhex("23 42 08 01 00 00"),
                            bytes.fromhex("23 42 10 2c 00 00"), bytes.fromhex("10 80 80")]
    assert fake.threshold == 120 and fake.leds & P.LED_IR
    dev.configure(threshold=10, ir_leds=False)
    assert fake.threshold == 30 and dev.threshold == 30 and not fake.leds & P.LED_IR
    fake.written.clear()
    dev.start()
    assert fake.written == [P.VIDEO_ON, P.START] and dev.state == "streaming"
    assert fake.started and fake.video_on
    fake.written.clear()
    dev.stop()
    assert fake.written == [P.VIDEO_OFF, P.STOP, bytes.fromhex("10 00 f0")]
    assert dev.state == "ready" and not fake.started
    dev.stop()  # not streaming: nothing
    dev.close()
    assert dev.state == "closed" and fake.claimed == set()


def test_the_threshold_falls_back_to_150_without_one_from_the_device() -> None:
    fake = FakeV100(info_reply=bytes.fromhex("09 40 00 00 00 00 2a 00 00"), status_reply=None)
    dev = device(fake)
    dev.open()
    info = dev.probe()
    assert info.serial == 42 and dev.status is None
    assert dev.size == (640, 480) and dev.rate == 100.0  # the config's, unverified
    dev.configure()
    assert fake.threshold == 150


def test_no_info_reply_is_an_input_error_naming_the_device() -> None:
    fake = FakeV100(info_reply=None)
    dev = device(fake, V100Config(reply_attempts=2))
    dev.open()
    with pytest.raises(InputError, match=r"bus 1 address 5 .*no reply to the device-info"):
        dev.probe()
    assert fake.written.count(P.INFO) == 2
    dev.assume_ready()
    assert dev.state == "ready"


def test_replies_among_other_data_are_found() -> None:
    fake = FakeV100()
    dev = device(fake)
    dev.open()
    fake._replies.append(bytes.fromhex("aa bb cc"))  # junk before the reply
    assert dev.request(P.INFO, P.is_info_reply) == make_info_reply()
    assert dev.stale_bytes == 3


def test_the_state_machine_refuses_steps_out_of_order() -> None:
    fake = FakeV100()
    dev = device(fake)
    with pytest.raises(RuntimeError, match="while closed"):
        dev.probe()
    dev.open()
    with pytest.raises(RuntimeError, match="needs ready"):
        dev.start()
    with pytest.raises(RuntimeError, match="needs streaming"):
        dev.read_frames()
    with pytest.raises(RuntimeError, match="needs closed"):
        dev.open()
    dev.probe()
    dev.configure()
    dev.start()
    fake.unplug()
    with pytest.raises(DeviceGone):
        dev.read_frames()
    assert dev.state == "gone"
    with pytest.raises(DeviceGone, match="gone"):
        dev.configure()
    dev.stop()
    dev.close()
    assert dev.state == "closed"


def test_a_device_unplugged_while_stopping_or_opening() -> None:
    fake = FakeV100()
    dev = device(fake)
    dev.open()
    dev.probe()
    dev.configure()
    dev.start()
    fake.unplug()
    dev.stop()  # best effort: no error
    assert dev.state == "gone"
    gone = FakeV100()
    gone.unplug()
    other = device(gone)
    with pytest.raises(DeviceGone):
        other.open()
    assert other.state == "gone"


def test_config_loads_from_toml(tmp_path: Path) -> None:
    path = tmp_path / "v100.toml"
    path.write_text('product_ids = [0x0125, 0x01ff]\nin_endpoint = 0x86\nrate = 120\n'
                    'size = [640, 480]\nstart_commands = ["10 f0 f0", "14 00", [18]]\n'
                    '[protocol]\nmessage_type = 0x1d\nthreshold_range = [40, 250]\n'
                    'filler_bytes = "ff bd"\n')
    config = V100Config.load(path)
    assert config.product_ids == (0x0125, 0x01FF) and config.in_endpoint == 0x86
    assert config.rate == 120.0 and config.size == (640, 480)
    assert config.start_commands == (bytes.fromhex("10 f0 f0"), P.VIDEO_ON, P.START)
    assert config.protocol.message_type == 0x1D
    assert config.protocol.threshold_range == (40, 250)
    assert config.protocol.filler_bytes == b"\xff\xbd"
    for text, problem in (("colour = 1\n", "unknown V100 setting 'colour'"),
                          ("[protocol]\nspeed = 1\n", "unknown protocol setting"),
                          ('start_commands = ["zz"]\n', "bad value for start_commands"),
                          ("rate = [\n", "malformed TOML")):
        path.write_text(text)
        with pytest.raises(InputError, match=problem):
            V100Config.load(path)
    with pytest.raises(InputError, match="not found"):
        V100Config.load(tmp_path / "none.toml")


# Camera ------------------------------------------------------------------------------


def test_cameras_are_found_probed_and_named_in_serial_order() -> None:
    fakes = [FakeV100(serial=9, address=2), FakeV100(serial=3, address=7),
             FakeV100(serial=5, address=8)]
    cameras = open_v100_cameras(2, api=FakeUsb([*fakes, OtherUsbDevice()]))
    assert [(c.name, c.serial) for c in cameras] == [("cam0", 3), ("cam1", 5)]
    assert fakes[0].disposed and not fakes[1].disposed  # the third one was let go
    assert "serial 3" in cameras[0].label
    for camera in cameras:
        camera.close()
    with pytest.raises(InputError, match="found 0 NaturalPoint camera"):
        open_v100_cameras(api=FakeUsb([OtherUsbDevice()]))
    with pytest.raises(InputError, match="need 4"):
        open_v100_cameras(4, api=FakeUsb(fakes))


def test_a_camera_that_does_not_answer_is_refused_and_the_others_released() -> None:
    good, mute = FakeV100(serial=1), FakeV100(serial=2, info_reply=None, address=9)
    with pytest.raises(InputError, match="no reply to the device-info"):
        open_v100_cameras(api=FakeUsb([good, mute]), config=V100Config(reply_attempts=1))
    assert good.disposed and good.claimed == set()


def test_frames_carry_runs_and_paint_an_image_only_when_asked() -> None:
    fake = FakeV100(frames=[blob(100, 200), np.empty((0, 3)), blob(300, 600, 6)])
    (camera,) = open_v100_cameras(api=FakeUsb([fake]))
    first = camera.grab()  # starts the stream
    assert isinstance(first, StripeFrame) and first._image is None
    assert first.runs.tolist() == blob(100, 200).tolist()
    image = first.image
    assert image.shape == (480, 640) and image.dtype == np.uint8
    assert (image == 255).sum() == 16 and image[101, 201] == 255 and first.image is image
    assert "runs=4" in repr(first)
    empty = camera.grab()
    assert len(empty.runs) == 0 and empty.image.max() == 0
    third = camera.grab()
    assert third.index == 2 and third.timestamp > empty.timestamp >= first.timestamp
    camera.close()


def test_stripe_detection_matches_the_image_detector_on_the_painted_frame() -> None:
    runs = np.concatenate([blob(50, 60), blob(200, 400, 7), [[300, 10, 11]]])
    frame = StripeFrame("cam0", 0, 0.0, runs, (640, 480))
    settings = DetectionSettings()
    from_runs = detect_stripes(frame, settings)
    from_image = ThresholdDetector(settings).detect(frame.image)
    np.testing.assert_allclose(from_runs.xy, from_image.xy, atol=1e-9)
    assert from_runs.area.tolist() == from_image.area.tolist() == [16, 49]  # 1 px < min area
    np.testing.assert_allclose(from_runs.xy[0], [61.5, 51.5])


def test_paint_runs() -> None:
    image = paint_runs(np.array([[0, 1, 3], [2, 0, 1]]), (4, 3), value=9)
    assert image.tolist() == [[0, 9, 9, 0], [0, 0, 0, 0], [9, 0, 0, 0]]
    assert paint_runs(np.empty((0, 3)), (4, 3)).sum() == 0


def test_frames_ending_in_one_transfer_are_dated_a_period_apart() -> None:
    both = P.encode_frame(blob(10, 10)) + P.encode_frame(blob(20, 20))
    bad = bytes.fromhex("0a 99") + bytes(62)  # damages the frame after it
    fake = FakeV100(frames=[both, bad + P.encode_frame(blob(5, 5)), blob(30, 30)])
    (camera,) = open_v100_cameras(api=FakeUsb([fake]))
    a, b = camera.grab(), camera.grab()
    assert b.timestamp - a.timestamp == pytest.approx(0.01)
    c = camera.grab()
    assert c.index == 3 and camera.corrupt == 1  # frame 2 was damaged: skipped, counted
    camera.close()


def test_a_camera_reopens_itself_on_grab() -> None:
    fake = FakeV100(frames=[blob(10, 10)], loop=True)
    dev = device(fake)
    camera = V100Camera(dev, "camX", threshold=99, ir_leds=False)
    assert camera.grab().camera == "camX"  # opened, probed, configured and started
    assert fake.threshold == 99 and not fake.leds & P.LED_IR
    camera.close()


# The bring-up command ----------------------------------------------------------------


def test_v100_probe_lists_dumps_streams_and_logs_a_replayable_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    frames = [blob(10 + k, 20 + k) for k in range(20)]
    fake = FakeV100(serial=0x0102, frames=frames, kernel_driver=True, power_up=bytes(6),
                    rate=100.0)
    monkeypatch.setattr(transport, "USB", FakeUsb([fake, OtherUsbDevice()]))
    log = tmp_path / "probe.jsonl"
    assert main(["v100-probe", "--log", str(log), "--seconds", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "2 NaturalPoint device(s)" in out and "(a known head tracker or pointer: not" in out
    assert "endpoint 0x82 IN bulk" in out and "detached a kernel driver" in out
    assert "stale input drained: 6 bytes" in out
    assert "serial 258, rate 100.0, size 640x480" in out
    assert re.search(r"20 frames \((9\d|10\d)\.\d Hz\)", out) and "0 corrupt" in out
    records = read_byte_log(log)
    assert any(r["dir"] == "note" and "131d:01ff" in r["text"] for r in records)
    assert json.loads(log.read_text().splitlines()[-1])["dir"] in ("in", "out", "note")

    # The fake replays what was logged; the driver, doing the same, writes the same bytes.
    replay = FakeV100.from_log(log)
    dev = device(replay)
    dev.open()
    dev.flush()
    info = dev.probe()
    assert info.serial == 0x0102
    dev.configure()
    dev.start()
    got = []
    while len(got) < 20:
        parsed, _ = dev.read_frames()
        got += parsed
    assert [f.runs.tolist() for f in got] == [f.tolist() for f in frames]
    dev.stop()
    assert replay.written == replay.expected_out


def test_v100_probe_without_devices_is_one_line_and_status_2(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr(transport, "USB", FakeUsb([]))
    assert main(["v100-probe", "--log", str(tmp_path / "x.jsonl")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no NaturalPoint device" in err


def test_v100_probe_reports_a_mute_device_and_goes_on(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    mute = FakeV100(info_reply=None, status_reply=None)
    gone = FakeV100(address=9)
    monkeypatch.setattr(transport, "USB", FakeUsb([mute, gone]))
    config = tmp_path / "v100.toml"
    config.write_text("reply_attempts = 1\nlost_after_timeouts = 1\nread_timeout_ms = 5\n")
    gone.unplug_after = 0
    assert main(["v100-probe", "--log", str(tmp_path / "p.jsonl"), "--seconds", "0.1",
                 "--v100-config", str(config), "--product-id", "0x01ff"]) == 0
    out = capsys.readouterr().out
    assert "no reply to the device-info request" in out
    assert "no data for 1 reads" in out  # the mute one streamed nothing
    assert "failed:" in out and "unplugged" in out  # the other vanished when streaming
    assert main(["v100-probe", "--log", str(tmp_path / "q.jsonl"), "--no-start",
                 "--product-id", "0x0001"]) == 2


def test_replay_of_errors(tmp_path: Path) -> None:
    log = tmp_path / "e.jsonl"
    log.write_text('{"dir": "in", "ep": 130, "error": "timeout"}\n'
                   '{"dir": "in", "ep": 130, "error": "Overflow"}\n'
                   '{"dir": "in", "ep": 130, "error": "gone"}\n')
    fake = FakeV100.from_log(log)
    link = UsbTransport(fake, api=FakeUsb([fake]))
    link.open()
    with pytest.raises(TransportTimeout):
        link.read()
    with pytest.raises(TransportError, match="Overflow"):
        link.read()
    with pytest.raises(DeviceGone):
        link.read()


def test_the_fake_checks_how_it_is_used() -> None:
    fake = FakeV100(rate=50.0, frames=[blob(1, 1)] * 3)
    with pytest.raises(usb.core.USBError, match="not claimed"):
        fake.write(0x02, P.INFO)
    with pytest.raises(usb.core.USBError, match="not claimed"):
        fake.read(0x82, 64)
    link = UsbTransport(fake, api=FakeUsb([fake]))
    link.open()
    with pytest.raises(usb.core.USBError, match="Invalid parameter"):
        fake.write(0x05, P.INFO)
    with pytest.raises(usb.core.USBError, match="Invalid parameter"):
        fake.read(0x81, 64)
    with pytest.raises(usb.core.USBError, match="Invalid configuration"):
        fake.set_configuration(3)
    assert isinstance(timeout_error(), usb.core.USBTimeoutError)
    for command in (P.VIDEO_ON, P.START):
        link.write(command)
    link.read(size=8)  # the first frame, paced at 50 Hz, cut to 8 bytes ...
    assert len(link.read()) == len(P.encode_frame(blob(1, 1))) - 8  # ... and its rest
    with pytest.raises(TransportTimeout):
        link.read(timeout_ms=1)  # the next frame is 20 ms away


def test_smoothed_timestamps_take_out_late_reads_and_follow_a_slow_camera() -> None:
    camera = V100Camera(device(FakeV100()))
    camera.rate = 100.0
    late = [0.000, 0.010, 0.027, 0.030, 0.040, 0.058, 0.060]  # two reads served late
    assert [round(camera._date(k, t), 6) for k, t in enumerate(late)] == \
        [0.0, 0.01, 0.02002, 0.03, 0.04, 0.05002, 0.06]
    slow = V100Camera(device(FakeV100()))
    slow.rate = 100.0
    stamps = [slow._date(k, k / 99.9) for k in range(2000)]  # 1000 ppm slow
    assert abs(stamps[-1] - 1999 / 99.9) < 0.002  # followed within the slew
    raw = V100Camera(device(FakeV100()), smooth=False)
    assert raw._date(3, 0.0421) == 0.0421
