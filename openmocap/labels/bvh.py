"""Biovision hierarchy (BVH) files: a skeleton and its joint angles over time.

``read_bvh`` reads the whole format: ``HIERARCHY``, one or more ``ROOT``
trees of ``JOINT`` and ``End Site`` blocks with ``OFFSET`` and ``CHANNELS``,
then ``MOTION``, ``Frames: N``, ``Frame Time: T`` and N rows of channel
values. End sites become joints named ``"<Parent>_End"``. Any malformed
input raises :class:`~openmocap.errors.InputError` naming the file and line.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openmocap.errors import InputError
from openmocap.output.atomic import write_atomic
from openmocap.skeleton import CHANNEL_NAMES, Joint, Skeleton

_CHANNELS = {name.lower(): name for name in CHANNEL_NAMES}


@dataclass
class BVH:
    """A BVH file's content.

    Attributes
    ----------
    skeleton : Skeleton
    frame_time : float
        Seconds between frames.
    motion : (F, n_channels) float64
        Channel values per frame, in the skeleton's channel order (degrees
        for rotations, skeleton units for positions).
    """

    skeleton: Skeleton
    frame_time: float
    motion: np.ndarray

    @property
    def rate(self) -> float:
        """Frames per second: ``1 / frame_time``, snapped to a whole number within 0.01 %
        (``Frame Time: .0083333`` is 120 Hz)."""
        rate = 1.0 / self.frame_time
        whole = round(rate)
        return float(whole) if whole > 0 and abs(rate - whole) <= 1e-4 * rate else rate

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])


class _Tokens:
    """Whitespace-separated words of the hierarchy, each with its 1-based line number."""

    def __init__(self, path: Path, lines: list[str]) -> None:
        self.path = path
        self.words: list[tuple[str, int]] = []
        for number, line in enumerate(lines, start=1):
            # Braces may touch other words ("End Site{"): split them off.
            for word in re.sub(r"([{}])", r" \1 ", line).split():
                self.words.append((word, number))
        self.pos = 0

    @property
    def line(self) -> int:
        if self.pos < len(self.words):
            return self.words[self.pos][1]
        return self.words[-1][1] if self.words else 1

    def error(self, problem: str) -> InputError:
        return InputError(self.path, f"line {self.line}: {problem}")

    def peek(self) -> str | None:
        return self.words[self.pos][0] if self.pos < len(self.words) else None

    def next(self, what: str) -> str:
        if self.pos >= len(self.words):
            raise self.error(f"expected {what}, found the end of the file")
        word = self.words[self.pos][0]
        self.pos += 1
        return word

    def expect(self, keyword: str) -> None:
        word = self.peek()
        if word is None or word.upper() != keyword.upper():
            found = "the end of the file" if word is None else repr(word)
            raise self.error(f"expected {keyword}, found {found}")
        self.pos += 1

    def number(self, what: str) -> float:
        word = self.next(what)
        try:
            value = float(word)
        except ValueError:
            self.pos -= 1
            raise self.error(f"expected {what}, found {word!r}") from None
        if not np.isfinite(value):
            self.pos -= 1
            raise self.error(f"{what} must be finite, found {word!r}")
        return value


def read_bvh(path: str | Path) -> BVH:
    """Read a BVH file; raises :class:`InputError` on a missing or malformed file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise InputError(path, "BVH file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read BVH file: {err}") from None
    lines = text.splitlines()
    motion_line = next(
        (i for i, line in enumerate(lines) if line.strip().upper() == "MOTION"), None
    )
    head = lines if motion_line is None else lines[:motion_line]
    tokens = _Tokens(path, head)
    joints = _parse_hierarchy(tokens)
    if motion_line is None:
        raise InputError(path, f"line {len(lines) + 1}: expected MOTION, found the end of the file")
    skeleton = Skeleton(joints)
    names = skeleton.names
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputError(path, f"joint names repeat: {', '.join(duplicates)}")
    frame_time, motion = _parse_motion(path, lines, motion_line, skeleton.n_channels)
    return BVH(skeleton, frame_time, motion)


def _parse_hierarchy(tokens: _Tokens) -> list[Joint]:
    tokens.expect("HIERARCHY")
    joints: list[Joint] = []
    tokens.expect("ROOT")
    _parse_joint(tokens, joints, parent=-1)
    while tokens.peek() is not None:
        tokens.expect("ROOT")
        _parse_joint(tokens, joints, parent=-1)
    return joints


MAX_DEPTH = 200
"""Joints nested deeper than this are refused (a human skeleton is about 10 deep)."""


def _parse_joint(tokens: _Tokens, joints: list[Joint], parent: int, depth: int = 0) -> None:
    if depth > MAX_DEPTH:
        raise tokens.error(f"joints nested deeper than {MAX_DEPTH}")
    name = tokens.next("a joint name")
    if name in "{}":
        tokens.pos -= 1
        raise tokens.error(f"expected a joint name, found {name!r}")
    tokens.expect("{")
    tokens.expect("OFFSET")
    offset = [tokens.number("an OFFSET value") for _ in range(3)]
    tokens.expect("CHANNELS")
    count_word = tokens.next("the channel count")
    if not (count_word.isascii() and count_word.isdigit()):
        tokens.pos -= 1
        raise tokens.error(f"expected the channel count, found {count_word!r}")
    channels = []
    for _ in range(int(count_word)):
        word = tokens.next("a channel name")
        if word.lower() not in _CHANNELS:
            tokens.pos -= 1
            raise tokens.error(
                f"unknown channel {word!r} (expected one of {', '.join(CHANNEL_NAMES)})"
            )
        channels.append(_CHANNELS[word.lower()])
    if len(set(channels)) != len(channels):
        tokens.pos -= 1
        raise tokens.error(f"joint {name!r} repeats a channel: {' '.join(channels)}")
    index = len(joints)
    joints.append(Joint(name, parent, np.array(offset), channels))
    while True:
        word = tokens.peek()
        if word is None:
            raise tokens.error(f"expected }} to close joint {name!r}, found the end of the file")
        upper = word.upper()
        if upper == "}":
            tokens.pos += 1
            return
        if upper == "JOINT":
            tokens.pos += 1
            _parse_joint(tokens, joints, parent=index, depth=depth + 1)
        elif upper == "END":
            tokens.pos += 1
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            site = [tokens.number("an OFFSET value") for _ in range(3)]
            tokens.expect("}")
            joints.append(Joint(f"{name}_End", index, np.array(site), [], is_end_site=True))
        else:
            raise tokens.error(f"expected JOINT, End Site or }}, found {word!r}")


def _parse_motion(
    path: Path, lines: list[str], motion_line: int, n_channels: int
) -> tuple[float, np.ndarray]:
    """Lines after ``MOTION`` -> (frame time s, (F, n_channels) values)."""
    i = motion_line + 1
    header: dict[str, tuple[str, int]] = {}
    for key in ("Frames", "Frame Time"):
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise InputError(path, f"line {i + 1}: expected '{key}:', found the end of the file")
        label, _, value = lines[i].partition(":")
        if " ".join(label.split()).lower() != key.lower() or not value.strip():
            raise InputError(path, f"line {i + 1}: expected '{key}: <value>', found {lines[i]!r}")
        header[key] = (value.strip(), i + 1)
        i += 1
    (frames_text, frames_line), (time_text, time_line) = header["Frames"], header["Frame Time"]
    if not (frames_text.isascii() and frames_text.isdigit()):
        raise InputError(path, f"line {frames_line}: bad frame count {frames_text!r}")
    n_frames = int(frames_text)
    try:
        frame_time = float(time_text)
    except ValueError:
        frame_time = float("nan")
    if not (np.isfinite(frame_time) and frame_time > 0 and np.isfinite(1.0 / frame_time)):
        raise InputError(path, f"line {time_line}: bad frame time {time_text!r}")
    rows = [(number, line) for number, line in enumerate(lines[i:], start=i + 1) if line.strip()]
    if len(rows) != n_frames:
        raise InputError(
            path, f"line {frames_line}: 'Frames: {n_frames}' but {len(rows)} rows follow"
        )
    if n_frames == 0:
        return frame_time, np.empty((0, n_channels))
    try:
        values = np.array(" ".join(line for _, line in rows).split(), dtype=np.float64)
    except ValueError:
        values = None
    if values is None or values.size != n_frames * n_channels or not np.isfinite(values).all():
        for number, line in rows:
            words = line.split()
            if len(words) != n_channels:
                raise InputError(
                    path, f"line {number}: expected {n_channels} values, found {len(words)}"
                )
            for word in words:
                try:
                    ok = np.isfinite(float(word))
                except ValueError:
                    ok = False
                if not ok:
                    raise InputError(path, f"line {number}: bad value {word!r}")
    return frame_time, values.reshape(n_frames, n_channels)


def _format(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0", "-") else text


def format_bvh(bvh: BVH, decimals: int = 4) -> str:
    """The text of a BVH file (numbers rounded to ``decimals``, trailing zeros dropped)."""
    out = ["HIERARCHY"]
    skeleton = bvh.skeleton

    def write(k: int, depth: int) -> None:
        joint = skeleton.joints[k]
        pad = "\t" * depth
        offset = " ".join(_format(v, 5) for v in joint.offset)
        if joint.is_end_site:
            out.extend([f"{pad}End Site", f"{pad}{{", f"{pad}\tOFFSET {offset}", f"{pad}}}"])
            return
        out.append(f"{pad}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
        out.extend([f"{pad}{{", f"{pad}\tOFFSET {offset}"])
        out.append(f"{pad}\tCHANNELS {len(joint.channels)} {' '.join(joint.channels)}".rstrip())
        for child in skeleton.children(k):
            write(child, depth + 1)
        out.append(f"{pad}}}")

    for root in (k for k, j in enumerate(skeleton.joints) if j.parent < 0):
        write(root, 0)
    out.extend(["MOTION", f"Frames: {bvh.n_frames}", f"Frame Time: {bvh.frame_time:.7f}"])
    for row in bvh.motion:
        out.append(" ".join(_format(v, decimals) for v in row))
    return "\n".join(out) + "\n"


def write_bvh(path: str | Path, bvh: BVH, decimals: int = 4) -> None:
    """Write ``bvh`` atomically (see :func:`format_bvh`).

    End sites must be named ``"<Parent>_End"`` to read back under the same names.
    """
    write_atomic(Path(path), format_bvh(bvh, decimals).encode())
