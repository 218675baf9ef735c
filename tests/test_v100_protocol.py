"""The V100 wire protocol: command bytes, the stripe codec and the streaming parser,
and the camera's behaviour on timeouts and unplugging (through the fake device)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from openmocap.cameras.v100 import protocol as P
from openmocap.cameras.v100.camera import open_v100_cameras
from openmocap.cameras.v100.device import StreamStalled, V100Config
from openmocap.cameras.v100.fake import FakeUsb, FakeV100
from openmocap.cameras.v100.transport import DeviceGone


def test_every_command_has_its_exact_bytes() -> None:
    assert P.VIDEO_OFF == b"\x14\x01"
    assert P.VIDEO_ON == b"\x14\x00"
    assert P.START == b"\x12"
    assert P.STOP == b"\x13"
    assert P.INFO == b"\x17"
    assert P.STATUS == b"\x1d"
    assert P.led_command(0x00, 0x80) == bytes.fromhex("10 00 80")  # IR off
    assert P.led_command(0xF0, 0xF0) == bytes.fromhex("10 f0 f0")  # all on
    assert P.set_leds(ir=True) == bytes.fromhex("10 80 80")
    assert P.set_leds(ir=False, green=True) == bytes.fromhex("10 20 a0")
    assert P.set_leds(red=True, green=False, blue=True, ir=False) == bytes.fromhex("10 50 f0")
    assert P.set_leds() == bytes.fromhex("10 00 00")
    assert P.threshold_command(150) == bytes.fromhex("15 96 01 00")
    assert P.threshold_command(5) == bytes.fromhex("15 1e 01 00")  # clamped to 30
    assert P.threshold_command(255) == bytes.fromhex("15 fd 01 00")  # clamped to 253
    assert P.threshold_command(10, low=0, high=255) == bytes.fromhex("15 0a 01 00")
    assert P.register_command(0x09, 0x10, 0x00, 0x01) == bytes.fromhex("19 09 10 00 01")
    assert P.imager_command(0x40, 0x1C, 0x5E) == bytes.fromhex("23 40 1c 5e 00 00")
    assert P.exposure_commands(400) == [bytes.fromhex("23 42 08 01 00 00"),
                                        bytes.fromhex("23 42 10 90 00 00")]
    assert P.exposure_commands(0) == [bytes.fromhex("23 42 08 00 00 00"),
                                      bytes.fromhex("23 42 10 01 00 00")]  # clamped to 1
    assert P.exposure_commands(9999)[1] == bytes.fromhex("23 42 10 e0 00 00")  # 480


def test_commands_refuse_values_that_are_not_bytes() -> None:
    with pytest.raises(ValueError, match="byte"):
        P.led_command(0x100, 0)
    with pytest.raises(ValueError, match="byte"):
        P.imager_command(0x42, -1, 0)


def test_the_info_reply_gives_serial_rate_size_and_threshold() -> None:
    reply = bytes.fromhex("10 40 00 00 00 12 34 00 00 00 64 02 80 01 e0 96")
    info = P.parse_info(reply)
    assert (info.serial, info.rate, info.width, info.height, info.threshold) == \
        (0x1234, 100.0, 640, 480, 150)
    assert info.size == (640, 480) and info.raw == reply
    # The C120's 9-byte reply holds the serial only.
    short = P.parse_info(bytes.fromhex("09 40 00 00 00 00 2a 00 00"))
    assert (short.serial, short.rate, short.size, short.threshold) == (42, None, None, None)
    with pytest.raises(ValueError, match="device-info"):
        P.parse_info(bytes.fromhex("07 20 00 01 12 34 00"))
    assert P.is_info_reply(reply) and not P.is_info_reply(b"\x00\x40")


def test_the_status_reply() -> None:
    status = P.parse_status(bytes.fromhex("07 20 00 01 ab cd 05"))
    assert (status.firmware_loaded, status.checksum, status.config) == (True, 0xABCD, 5)
    assert not P.parse_status(bytes.fromhex("07 20 00 00 00 00 00")).firmware_loaded
    with pytest.raises(ValueError, match="status"):
        P.parse_status(bytes.fromhex("07 21 00 01 ab cd 05"))
    assert not P.is_status_reply(bytes.fromhex("07 20 00"))


def test_stripe_bytes_carry_the_high_bits_in_the_flags() -> None:
    # vline 269 = 0x10D (bit 8 -> 0x20), hstart 561 = 0x231 (bit 9 -> 0x10),
    # hstop 565 = 0x235 (bit 9 -> 0x08); [row, x_start, x_end) with hstop inclusive.
    assert P.encode_stripes(np.array([[269, 561, 566]])) == bytes.fromhex("0d 31 35 38")
    # hstart 0x1FF (bit 8 -> 0x80), hstop 0x17F (bit 8 -> 0x40).
    assert P.encode_stripes(np.array([[1, 0x17F, 0x180]])) == bytes.fromhex("01 7f 7f c0")
    decoded = P.decode_stripes(bytes.fromhex("0d 31 35 38 01 7f 7f c0"))
    assert decoded[:, :3].tolist() == [[269, 561, 565], [1, 0x17F, 0x17F]]
    assert P.stripes_to_runs(decoded).tolist() == [[269, 561, 566], [1, 0x17F, 0x180]]


def test_the_encoder_refuses_what_the_layout_cannot_carry() -> None:
    with pytest.raises(ValueError, match="row outside"):
        P.encode_stripes(np.array([[512, 0, 4]]))
    with pytest.raises(ValueError, match="x_end > x_start"):
        P.encode_stripes(np.array([[3, 7, 7]]))
    with pytest.raises(ValueError, match="end-of-frame"):
        P.encode_stripes(np.array([[0, 0, 1]]))
    narrow = P.ProtocolConfig(hstart_bit9=0, hstop_bit9=0)
    assert narrow.limits == (511, 511, 511)
    with pytest.raises(ValueError, match="x_start outside"):
        P.encode_stripes(np.array([[3, 600, 602]]), narrow)


def test_a_frame_is_messages_of_at_most_15_stripes_ending_in_a_zero_stripe() -> None:
    runs = np.array([[r, 10, 14] for r in range(1, 21)])  # 20 stripes + the end stripe
    data = P.encode_frame(runs)
    assert data[:2] == bytes((0x3E, 0x1C))  # a full message: 62 bytes ...
    assert data[62:64] == b"\x7f\x5f"  # ... then 2 filler bytes
    assert data[64:66] == bytes((2 + 6 * 4, 0x1C))  # 5 stripes + the zero stripe
    assert data[-4:] == bytes(4) and len(data) == 64 + 26
    assert P.encode_frame(np.empty((0, 3))) == bytes.fromhex("06 1c 00 00 00 00")


# Random frames: non-overlapping runs in a 640x480 image, never the (0, 0) one-pixel run.
@st.composite
def frames(draw: st.DrawFn) -> np.ndarray:
    rows = draw(st.lists(st.integers(0, 479), max_size=30, unique=True))
    runs = []
    for row in rows:
        cuts = sorted(draw(st.lists(st.integers(0, 640), min_size=0, max_size=6, unique=True)))
        for start, end in zip(cuts[::2], cuts[1::2], strict=False):
            if (row, start, end) != (0, 0, 1):
                runs.append((row, start, end))
    return np.array(runs, dtype=np.int64).reshape(-1, 3)


def _sorted(runs: np.ndarray) -> list[list[int]]:
    runs = np.asarray(runs).reshape(-1, 3)
    return runs[np.lexsort((runs[:, 1], runs[:, 0]))].tolist()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames(), min_size=1, max_size=5), st.data())
def test_encode_then_parse_in_any_split_gives_the_frames_back(
        sent: list[np.ndarray], data: st.DataObject) -> None:
    stream = b"".join(P.encode_frame(f) for f in sent)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    parser = P.StripeParser(size=(640, 480))
    got = []
    for start, end in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        got += parser.feed(stream[start:end])
    assert [f.corrupt for f in got] == [False] * len(sent)
    assert [f.runs.tolist() for f in got] == [_sorted(f) for f in sent]
    assert not parser.in_frame
    assert parser.stats.corrupt == 0 and parser.stats.frames == len(sent)


@settings(max_examples=40, deadline=None)
@given(frames())
def test_stripes_round_trip(runs: np.ndarray) -> None:
    stripes = P.decode_stripes(P.encode_stripes(runs))
    assert P.stripes_to_runs(stripes).tolist() == runs.tolist()


def test_a_frame_split_across_transfers_at_every_byte_comes_out_whole() -> None:
    runs = np.array([[200 + r, 600, 630] for r in range(40)])  # 3 messages
    data = P.encode_frame(runs) + P.encode_frame(np.array([[5, 5, 9]]))
    for cut in range(1, len(data)):
        parser = P.StripeParser()
        first = parser.feed(data[:cut])
        rest = parser.feed(data[cut:])
        assert [f.runs.tolist() for f in first + rest] == [runs.tolist(), [[5, 5, 9]]], cut


def test_a_frame_spans_many_transfers_and_waits_for_its_end() -> None:
    runs = np.array([[r, 1, 3] for r in range(1, 50)])
    data = P.encode_frame(runs)
    parser = P.StripeParser()
    packets = [data[i:i + 64] for i in range(0, len(data), 64)]
    assert all(parser.feed(p) == [] for p in packets[:-1])
    assert parser.in_frame
    (frame,) = parser.feed(packets[-1])
    assert frame.runs.tolist() == runs.tolist() and not parser.in_frame


def test_a_falling_vline_ends_a_frame_without_a_zero_stripe() -> None:
    body = P.encode_stripes(np.array([[10, 1, 3], [11, 1, 3], [4, 7, 9], [5, 7, 9]]))
    parser = P.StripeParser()
    (frame,) = parser.feed(bytes((2 + len(body), 0x1C)) + body)
    assert frame.runs.tolist() == [[10, 1, 3], [11, 1, 3]]
    (second,) = parser.feed(bytes.fromhex("06 1c 00 00 00 00"))
    assert second.runs.tolist() == [[4, 7, 9], [5, 7, 9]]
    # With the rule off, all four stripes are one frame.
    off = P.StripeParser(P.ProtocolConfig(end_on_vline_decrease=False))
    assert off.feed(bytes((2 + len(body), 0x1C)) + body) == []
    assert len(off.feed(bytes.fromhex("06 1c 00 00 00 00"))[0].runs) == 4


def test_padding_nop_messages_and_filler_are_skipped() -> None:
    frame = P.encode_frame(np.array([[3, 4, 8]]))
    padding = bytes([0xEF]) + bytes(63)  # one padding packet
    nop = bytes((4, 0x7E, 1, 2))
    parser = P.StripeParser()
    got = parser.feed(padding + frame)
    got += parser.feed(nop)
    got += parser.feed(frame)
    assert [f.runs.tolist() for f in got] == [[[3, 4, 8]], [[3, 4, 8]]]
    assert parser.stats.padding == 2 and parser.stats.corrupt == 0


@pytest.mark.parametrize("damage, problem", [
    (bytes.fromhex("0a 55 01 02 03 04 05 06 07 08"), "bad message header"),  # unknown type
    (bytes.fromhex("41 1c") + bytes(63), "bad message header"),  # longer than 0x3E
    (bytes.fromhex("07 1c 01 02 03 04 05"), "bad message header"),  # not whole stripes
    (bytes.fromhex("06 1c 08 09 03 00"), "ends before it starts"),  # hstop < hstart
    (bytes.fromhex("06 1c ff 09 0a 20"), "outside the 640x480"),  # row 511
])
def test_corrupt_data_flags_its_frame_and_the_stream_recovers(damage: bytes,
                                                              problem: str) -> None:
    good = P.encode_frame(np.array([[20, 30, 35], [21, 30, 35]]))
    parser = P.StripeParser(size=(640, 480))
    # The damage sits in the middle of a frame: an open frame, the damage, its end.
    start = P.encode_frame(np.array([[7, 1, 4]]))[:-4]  # a frame without its zero stripe
    start = bytes((start[0] - 4,)) + start[1:]
    got = parser.feed(start) + parser.feed(damage) + parser.feed(bytes.fromhex("06 1c 00 00 00 00"))
    got += parser.feed(good)
    assert [f.corrupt for f in got] == [True, False]
    assert problem in got[0].problem and len(got[0].runs) == 0
    assert got[1].runs.tolist() == [[20, 30, 35], [21, 30, 35]]
    assert parser.stats.corrupt_frames == 1 and parser.stats.frames == 2


def test_overlapping_stripes_are_corrupt() -> None:
    body = P.encode_stripes(np.array([[5, 1, 9], [5, 4, 12]])) + bytes(4)
    (frame,) = P.StripeParser().feed(bytes((2 + len(body), 0x1C)) + body)
    assert frame.corrupt and "overlap" in frame.problem


def test_a_bad_header_skips_to_the_next_usb_packet_only() -> None:
    good = P.encode_frame(np.array([[2, 2, 5]]))
    packet = bytes.fromhex("0a 99") + bytes(62)  # a damaged 64-byte packet
    got = P.StripeParser().feed(packet + good + good)
    # The frame the damage may have belonged to is flagged; the rest of the transfer is read.
    assert [(f.corrupt, f.runs.tolist()) for f in got] == [(True, []), (False, [[2, 2, 5]])]


def _camera(fake: FakeV100, **config: object):
    (camera,) = open_v100_cameras(1, V100Config(**config), api=FakeUsb([fake]))
    return camera


def blob(row: int, col: int) -> np.ndarray:
    return np.array([[row + k, col, col + 4] for k in range(4)])


def test_timeouts_while_streaming_are_waited_out_until_too_many() -> None:
    fake = FakeV100(frames=[blob(10, 10), blob(20, 20)])
    camera = _camera(fake, lost_after_timeouts=3)
    camera.open()
    fake.time_out(2)  # two reads time out, then the frames come
    assert camera.grab().runs.tolist() == blob(10, 10).tolist()
    assert camera.device.timeouts == 2
    assert camera.grab().index == 1
    with pytest.raises(StreamStalled, match="no data for 3 reads"):
        camera.grab()  # the fake has nothing more: three timeouts in a row
    assert camera.device.state == "streaming"  # stalled, but still there: it can be stopped
    camera.close()
    assert fake.written[-3:] == [P.VIDEO_OFF, P.STOP, bytes.fromhex("10 00 f0")]


def test_unplugged_mid_frame_keeps_the_frames_before_and_drops_the_half_frame() -> None:
    long = np.array([[100 + r, 50, 60] for r in range(40)])  # 3 USB packets
    fake = FakeV100(frames=[blob(10, 10), long, blob(30, 30)], transfer_size=64,
                    unplug_after=2)  # the first frame, then one packet of the second
    camera = _camera(fake)
    camera.open()
    assert camera.grab().runs.tolist() == blob(10, 10).tolist()
    with pytest.raises(DeviceGone, match="unplugged"):
        camera.grab()
    assert camera.device.parser.in_frame  # the half frame was never returned
    assert camera.device.state == "gone"
    camera.close()  # closing a vanished device is quiet
    assert fake.disposed


# Damaged and random streams: the parser never raises; every frame it returns is either
# flagged corrupt (no runs) or holds runs inside the image that do not overlap.
@st.composite
def damaged_streams(draw: st.DrawFn) -> bytes:
    stream = bytearray(b"".join(P.encode_frame(f) for f in draw(st.lists(frames(), max_size=3))))
    for _ in range(draw(st.integers(0, 4))):
        if stream and draw(st.booleans()):
            stream[draw(st.integers(0, len(stream) - 1))] = draw(st.integers(0, 255))
        else:
            at = draw(st.integers(0, len(stream)))
            stream[at:at] = draw(st.binary(max_size=8))
    return bytes(stream)


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(damaged_streams() | st.binary(max_size=400), st.data())
def test_damaged_or_random_bytes_never_break_the_parser(stream: bytes,
                                                        data: st.DataObject) -> None:
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=6)))
    parser = P.StripeParser(size=(640, 480))
    got = []
    for start, end in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        got += parser.feed(stream[start:end])
    assert parser.stats.frames == len(got)
    assert parser.stats.corrupt_frames == sum(f.corrupt for f in got)
    for frame in got:
        runs = frame.runs
        assert runs.dtype == np.int32 and runs.shape[1:] == (3,)
        if frame.corrupt:
            assert len(runs) == 0 and frame.problem
        elif len(runs):
            assert (runs[:, 2] > runs[:, 1]).all() and runs.min() >= 0
            assert runs[:, 0].max() < 480 and runs[:, 2].max() <= 640


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=40))
def test_random_replies_parse_or_raise_value_error(reply: bytes) -> None:
    for parse in (P.parse_info, P.parse_status):
        try:
            parse(reply)
        except ValueError as err:
            assert "not a" in str(err) and len(str(err).splitlines()) == 1
