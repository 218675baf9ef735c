"""Every file reader, fed damaged and random input (hypothesis).

Each reader gets mutations of a valid file (bytes flipped, cut short, lines deleted,
duplicated or swapped, tokens swapped, numbers replaced by nan, inf, huge, negative or
words, TOML values of the wrong type) and random bytes. It must return a result or raise
:class:`~openmocap.errors.InputError` whose message is one line naming the file: no other
exception, no warning (the suite turns warnings into errors), no hang.
"""

from __future__ import annotations

import copy
import datetime
import re
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from openmocap.errors import InputError

FUZZ = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def read_or_refuse(read: Callable[[Path], Any], path: Path, data: bytes) -> Any:
    """``read(path)`` of ``data`` written to ``path``: its result, or None after an
    InputError whose message is one line holding the path."""
    path.write_bytes(data)
    try:
        return read(path)
    except InputError as err:
        message = str(err)
        assert str(path) in message, message
        assert len(message.splitlines()) == 1, message
        return None


# --- mutations ---------------------------------------------------------------------------

ODD_NUMBERS = ["nan", "NaN", "inf", "-inf", "1e309", "-1e309", "1e300", "-1", "0", "-0.0",
               "99999999999999999999", "4294967296", "x", "", "true", "1.5", "1e-320"]
NUMBER = re.compile(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?")


@st.composite
def mutated(draw: st.DrawFn, valid: bytes) -> bytes:
    """``valid`` with one to three damages."""
    data = valid
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["flip", "cut", "line", "token", "number"]))
        if kind == "flip" and data:
            at = draw(st.integers(0, len(data) - 1))
            data = data[:at] + bytes([draw(st.integers(0, 255))]) + data[at + 1:]
        elif kind == "cut":
            data = data[:draw(st.integers(0, len(data)))]
        elif kind == "line":
            lines = data.split(b"\n")
            i, j = (draw(st.integers(0, len(lines) - 1)) for _ in range(2))
            how = draw(st.sampled_from(["delete", "duplicate", "swap"]))
            if how == "delete":
                del lines[i]
            elif how == "duplicate":
                lines.insert(j, lines[i])
            else:
                lines[i], lines[j] = lines[j], lines[i]
            data = b"\n".join(lines)
        elif kind == "token":
            tokens = re.split(rb"(\s+)", data)
            words = [k for k, t in enumerate(tokens) if t.strip()]
            if len(words) >= 2:
                i, j = (draw(st.sampled_from(words)) for _ in range(2))
                tokens[i], tokens[j] = tokens[j], tokens[i]
                data = b"".join(tokens)
        else:
            numbers = list(NUMBER.finditer(data))
            if numbers:
                m = draw(st.sampled_from(numbers))
                odd = draw(st.sampled_from(ODD_NUMBERS)).encode()
                data = data[:m.start()] + odd + data[m.end():]
    return data


TOML_VALUES = st.one_of(
    st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e300, -1.0, 0, -1, 10**30,
                     10**400,
                     True, "", "x", [], [1], {}, {"a": 1}, [[1, 2], [3]], ["a", "b"],
                     datetime.date(2026, 1, 1)]),
    st.integers(), st.floats(), st.text(max_size=5),
    st.lists(st.floats() | st.integers(), max_size=4),
).map(copy.deepcopy)  # the sampled lists and tables are changed in place later


@st.composite
def toml_mutated(draw: st.DrawFn, valid: dict[str, Any]) -> bytes:
    """``valid`` (a TOML document) with a value or a table replaced, added or removed."""
    data = tomllib.loads(tomli_w.dumps(valid))  # a deep copy
    for _ in range(draw(st.integers(1, 2))):
        node: Any = data
        while True:  # walk down to a table or an array of values
            keys = list(node) if isinstance(node, dict) else list(range(len(node)))
            if not keys:
                break
            key = draw(st.sampled_from(keys))
            if isinstance(node[key], dict | list) and node[key] and draw(st.booleans()):
                node = node[key]
                continue
            how = draw(st.sampled_from(["replace", "delete", "add"]))
            if how == "replace":
                node[key] = draw(TOML_VALUES)
            elif how == "delete":
                del node[key]
            elif isinstance(node, dict):
                node[draw(st.text(min_size=1, max_size=6))] = draw(TOML_VALUES)
            break
    return tomli_w.dumps(data).encode()


def damaged(valid: bytes, document: dict[str, Any] | None = None) -> st.SearchStrategy[bytes]:
    """Mutations of ``valid`` (and of ``document``, its TOML), and random bytes and text."""
    choices = [mutated(valid), st.binary(max_size=300),
               st.text(max_size=300).map(lambda t: t.encode("utf-8", "surrogatepass"))]
    if document is not None:
        choices.insert(1, toml_mutated(document))
    return st.one_of(choices)


# --- valid files, written by the project's own writers -----------------------------------

def _calibration() -> dict[str, Any]:
    from openmocap.calibration.camera import Calibration, CameraModel
    from openmocap.calibration.io import calibration_to_dict

    K = [[769.0, 0, 321.5], [0, 769.0, 238.2], [0, 0, 1]]
    cameras = [CameraModel(f"cam{i}", (640, 480), K, [-0.08, 0.01, 0.001, -0.0005, 0.0],
                           [0.1, -0.4 * i, 0.05], [100.0, -50.0, 3500.0]) for i in range(2)]
    return calibration_to_dict(Calibration(cameras, "mm", {"error": 0.21}))


LABELS = {"cam0": {"Head": [312.4, 88.1], "LeftWrist": [401.0, 250.2]},
          "cam1": {"Head": [290.7, 95.0]}}


def _table(names: int = 5, frames: int = 6):
    from openmocap.types import MarkerTable

    rng = np.random.default_rng(7)
    xyz = rng.uniform(-400.0, 400.0, (frames, names, 3)) + [0.0, 0.0, 900.0]
    xyz[:, :, 2] += np.linspace(0, 800, names)  # taller than wide: Z is up
    xyz[2, 1] = np.nan
    return MarkerTable([f"M{k}" for k in range(names)], xyz, 100.0, "mm")


def _model_document(folder: Path) -> dict[str, Any]:
    from openmocap.labels.model import MarkerModel

    table = _table()
    model = MarkerModel(table.names)
    model.learn(table.names, table.xyz)
    model.save(folder / "valid_model.toml")
    return tomllib.loads((folder / "valid_model.toml").read_text())


def _bvh_text() -> bytes:
    """The CMU fixture's skeleton and its first four frames."""
    lines = (FIXTURES / "cmu" / "131_02_excerpt.bvh").read_bytes().splitlines()
    motion = next(i for i, line in enumerate(lines) if line.strip() == b"MOTION")
    head = lines[:motion + 1] + [b"Frames: 4"] + lines[motion + 2:motion + 3]
    return b"\n".join(head + lines[motion + 3:motion + 7]) + b"\n"


# --- the readers -------------------------------------------------------------------------

@FUZZ
@given(data=st.data())
def test_load_calibration(folder: Path, data: st.DataObject) -> None:
    from openmocap.calibration.io import load_calibration

    document = _calibration()
    blob = data.draw(damaged(tomli_w.dumps(document).encode(), document))
    calibration = read_or_refuse(load_calibration, folder / "calibration.toml", blob)
    if calibration is not None:
        for camera in calibration.cameras:
            assert np.isfinite(camera.K).all() and np.isfinite(camera.rvec).all()
            assert np.isfinite(camera.tvec).all() and np.isfinite(camera.dist).all()
            assert min(camera.size) > 0


@FUZZ
@given(data=st.data())
def test_read_labels(folder: Path, data: st.DataObject) -> None:
    from openmocap.labels.labels_file import read_labels

    blob = data.draw(damaged(tomli_w.dumps(LABELS).encode(), LABELS))
    labels = read_or_refuse(read_labels, folder / "labels.toml", blob)
    if labels is not None:
        assert all(np.isfinite(xy).all() for table in labels.values() for xy in table.values())


@FUZZ
@given(data=st.data())
def test_load_model(folder: Path, data: st.DataObject) -> None:
    from openmocap.labels.model import load_model

    document = _model_document(folder)
    blob = data.draw(damaged(tomli_w.dumps(document).encode(), document))
    model = read_or_refuse(load_model, folder / "model.toml", blob)
    if model is not None:
        model.statistics()
        model.rigid()


@FUZZ
@given(data=st.data())
def test_read_settings(folder: Path, data: st.DataObject) -> None:
    from openmocap.settings import Settings

    document = Settings().to_dict()
    blob = data.draw(damaged(tomli_w.dumps(document).encode(), document))
    read_or_refuse(Settings.load, folder / "settings.toml", blob)


V100_TOML = {"product_ids": [0x0125], "in_endpoint": 0x86, "rate": 120.0, "size": [640, 480],
             "ir_leds": True, "start_commands": ["14 00", [18]],
             "protocol": {"message_type": 0x1C, "threshold_range": [40, 250],
                          "filler_bytes": "ff bd", "hstop_inclusive": True}}


@FUZZ
@given(data=st.data())
def test_v100_config(folder: Path, data: st.DataObject) -> None:
    from openmocap.cameras.v100 import protocol as P
    from openmocap.cameras.v100.device import V100Config

    blob = data.draw(damaged(tomli_w.dumps(V100_TOML).encode(), V100_TOML))
    config = read_or_refuse(V100Config.load, folder / "v100.toml", blob)
    if config is not None:  # what it reads can drive the parser
        P.StripeParser(config.protocol, config.size).feed(bytes(range(256)) * 2)


@FUZZ
@given(blob=st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_read_toml(folder: Path, blob: bytes) -> None:
    from openmocap.toml_file import read_toml

    read_or_refuse(lambda p: read_toml(p, "settings file"), folder / "any.toml", blob)


@FUZZ
@given(data=st.data())
def test_trc_as_motion_and_template(folder: Path, data: st.DataObject) -> None:
    from openmocap.labels.template import load_template
    from openmocap.motion.sources import load_motion
    from openmocap.output.trc import read_trc, write_trc

    write_trc(folder / "valid.trc", _table())
    blob = data.draw(damaged((folder / "valid.trc").read_bytes()))
    path = folder / "motion.trc"
    table = read_or_refuse(read_trc, path, blob)
    if table is not None:
        assert np.isfinite(table.rate) and table.rate > 0
    motion = read_or_refuse(load_motion, path, blob)
    if motion is not None:
        assert not np.isinf(motion.xyz).any()
        read_or_refuse(load_template, path, blob)


@FUZZ
@given(data=st.data())
def test_c3d_both_readers(folder: Path, data: st.DataObject) -> None:
    from openmocap.motion.c3d import read_c3d
    from openmocap.output.c3d import read_c3d_points, write_c3d

    write_c3d(folder / "valid.c3d", _table(3, 4))
    blob = data.draw(damaged((folder / "valid.c3d").read_bytes()))
    read_or_refuse(read_c3d, folder / "motion.c3d", blob)
    read_or_refuse(read_c3d_points, folder / "points.c3d", blob)


@FUZZ
@given(data=st.data())
def test_read_bvh_and_its_motion(folder: Path, data: st.DataObject) -> None:
    from openmocap.labels.bvh import read_bvh
    from openmocap.labels.template import load_template
    from openmocap.motion.sources import load_motion

    blob = data.draw(damaged(_bvh_text()))
    path = folder / "motion.bvh"
    bvh = read_or_refuse(read_bvh, path, blob)
    if bvh is not None:
        assert np.isfinite(bvh.motion).all() and bvh.rate > 0
        motion = read_or_refuse(load_motion, path, blob)
        if motion is not None:
            assert not np.isinf(motion.xyz).any()
        read_or_refuse(load_template, path, blob)


# --- what the fuzzing found, kept as plain cases ---------------------------------------------

BVH_HEAD = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n"
FOUND = {
    "settings.toml": [
        f"[tracks]\ngate_mm = {10**400}\n",  # OverflowError in float()
        "[__class__]\ndetection = 1\n",  # AttributeError: the class is a dataclass too
        "[tracks]\ngate_mm = inf\n",  # accepted
        "[tracking]\nalpha = nan\n",
    ],
    "calibration.toml": ["a = " + "[" * 3000 + "\n"],  # RecursionError in tomllib
    "v100.toml": [
        "product_ids = [inf]\n",  # OverflowError in int()
        "rate = -1\n", "read_size = 'big'\n",  # accepted
        "[protocol]\npacket_size = -64\n",  # accepted: the parser then never ends
        "[protocol]\nmax_message = 'x'\n",  # accepted: TypeError when parsing
    ],
    "motion.bvh": [
        BVH_HEAD + "}\nMOTION\nFrames: \u00b2\nFrame Time: 0.01\n0\n",  # int("²")
        "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS \u00b3 Xrotation\n}\nMOTION\n",
        BVH_HEAD + "}\nMOTION\nFrames: 1\nFrame Time: 5e-324\n0\n",  # rate: round(inf)
        BVH_HEAD + "JOINT b\n{\nOFFSET 0 0 0\nCHANNELS 0\n" * 3000,  # RecursionError
        BVH_HEAD.replace("Xrotation", "Xposition")
        + "}\nMOTION\nFrames: 1\nFrame Time: 0.01\n1e308\n",  # overflow in mm
    ],
    "template.bvh": [  # the rest pose overflows
        BVH_HEAD + "JOINT b\n{\nOFFSET 1e308 0 0\nCHANNELS 0\nEnd Site\n{\nOFFSET 1e308 0 0\n"
        "}\n}\n}\nMOTION\nFrames: 1\nFrame Time: 0.01\n0\n",
    ],
    "motion.trc": [  # the rate from the Time column: 1 / 1e-320, inf - inf
        "PathFileType\t4\t(X/Y/Z)\tx\nDataRate\nx\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n"
        f"1\t0\t1\t2\t3\n2\t{t}\t1\t2\t3\n3\t1\t1\t2\t3\n" for t in ("1e-320", "inf")
    ] + ["PathFileType\t4\t(X/Y/Z)\tx\nDataRate\tUnits\n100\tm\nFrame#\tTime\tA\tB\n"
         "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n1\t0\t1\t2\t3\t1e306\t0\t1\n"],  # inf in mm
}


def _reader(name: str) -> Callable[[Path], Any]:
    from openmocap.calibration.io import load_calibration
    from openmocap.cameras.v100.device import V100Config
    from openmocap.labels.template import load_template
    from openmocap.motion.sources import load_motion
    from openmocap.settings import Settings

    return {"settings.toml": Settings.load, "calibration.toml": load_calibration,
            "template.bvh": load_template, "v100.toml": V100Config.load}.get(name, load_motion)


@pytest.mark.parametrize("damage", ["cut inside the parameters", "labels' dimension count",
                                    "frame count's type and dimensions"])
def test_a_damaged_c3d_parameter_section_is_refused_before_ezc3d_hangs_or_crashes(
        tmp_path: Path, damage: str) -> None:
    """Each hung ezc3d 1.7 (the first two) or crashed it (a segmentation fault) before."""
    from openmocap.motion.c3d import read_c3d
    from openmocap.output.c3d import write_c3d

    write_c3d(tmp_path / "valid.c3d", _table(3, 4))
    data = bytearray((tmp_path / "valid.c3d").read_bytes())
    labels = data.index(b"LABELS")  # name (6), offset (2), type (1), dimension count (1)
    frames = data.index(b"FRAMES")
    if damage == "cut inside the parameters":
        data = data[:frames + 6]
    elif damage == "labels' dimension count":
        data[labels + 9] = 0x7F
    else:
        data[frames + 8:frames + 10] = b"\xff\xff"
    assert read_or_refuse(read_c3d, tmp_path / "damaged.c3d", bytes(data)) is None


@pytest.mark.parametrize(("name", "text"), [(n, t) for n, ts in FOUND.items() for t in ts],
                         ids=[f"{n}-{k}" for n, ts in FOUND.items() for k in range(len(ts))])
def test_what_the_fuzzing_found_is_refused(tmp_path: Path, name: str, text: str) -> None:
    path = tmp_path / name
    assert read_or_refuse(_reader(name), path, text.encode()) is None
