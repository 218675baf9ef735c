from pathlib import Path

import cv2
import numpy as np
import pytest

from openmocap.calibration.camera import Calibration, CameraModel
from openmocap.calibration.io import load_calibration, save_calibration
from openmocap.errors import InputError


def camera(name: str = "cam0") -> CameraModel:
    K = [[769.0, 0, 321.5], [0, 769.0, 238.2], [0, 0, 1]]
    return CameraModel(name, (640, 480), K, [-0.08, 0.01, 0.001, -0.0005, 0.0],
                       [0.1, -0.4, 0.05], [100.0, -50.0, 3500.0])


def test_projection_matches_opencv() -> None:
    cam = camera()
    points = np.random.default_rng(1).uniform(-800, 800, (50, 3))
    expected, _ = cv2.projectPoints(points, cam.rvec, cam.tvec, cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(points), expected.reshape(-1, 2), atol=1e-9)


def test_undistort_inverts_projection() -> None:
    cam = camera()
    points = np.random.default_rng(2).uniform(-800, 800, (50, 3))
    normalised = cam.undistort(cam.project(points))
    cam_xyz = points @ cam.R.T + cam.tvec
    np.testing.assert_allclose(normalised, cam_xyz[:, :2] / cam_xyz[:, 2:], atol=1e-10)


def test_round_trip_keeps_unknown_keys(tmp_path: Path) -> None:
    cam = camera()
    cam.extra["fisheye"] = False
    calibration = Calibration([cam, camera("cam1")], "mm", {"error": 0.21, "tool": "anipose"})
    save_calibration(calibration, tmp_path / "calibration.toml")
    back = load_calibration(tmp_path / "calibration.toml")
    assert back.names == ["cam0", "cam1"] and back.units == "mm"
    assert back.metadata == {"error": 0.21, "tool": "anipose"}
    assert back.cameras[0].extra == {"fisheye": False}
    np.testing.assert_array_equal(back.cameras[0].K, cam.K)
    np.testing.assert_array_equal(back.cameras[0].rvec, cam.rvec)


def test_reads_anipose_layout_without_names_or_metadata(tmp_path: Path) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text(
        '[cam_0]\nname = "A"\nsize = [1280, 1024]\n'
        "matrix = [[1000.0, 0.0, 640.0], [0.0, 1000.0, 512.0], [0.0, 0.0, 1.0]]\n"
        "distortions = [0.0, 0.0, 0.0, 0.0, 0.0]\n"
        "rotation = [0.0, 0.0, 0.0]\ntranslation = [0.0, 0.0, 0.0]\n"
    )
    cal = load_calibration(path)
    assert cal.names == ["A"] and cal.cameras[0].size == (1280, 1024) and cal.units == "mm"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[cam_0\n", "malformed TOML"),
        ("[metadata]\nunits = 'mm'\n", "no [cam_N] sections"),
        ("[cam_0]\nsize = [640, 480]\nmatrix = [[1,0,0],[0,1,0],[0,0,1]]\nrotation=[0,0,0]\n",
         "has no 'translation'"),
        ("[cam_0]\nsize = [640, 480]\nmatrix = [[1,0,0],[0,1,0]]\nrotation=[0,0,0]\n"
         "translation=[0,0,0]\n", "matrix must have shape (3, 3)"),
        ("[cam_0]\nsize = [640, 480]\nmatrix = [[1,0,0],[0,1,0],[0,0,1]]\nrotation=[0,0,0]\n"
         "translation=[0,0,0]\n[metadata]\nunits = 'inch'\n", "units must be one of"),
    ],
)
def test_bad_calibration_names_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_calibration(path)
    assert str(path) in str(info.value) and message in str(info.value)


GOOD_SECTION = {
    "size": "[640, 480]",
    "matrix": "[[769.0, 0.0, 321.5], [0.0, 769.0, 238.2], [0.0, 0.0, 1.0]]",
    "distortions": "[-0.08, 0.01, 0.001, -0.0005, 0.0]",
    "rotation": "[0.1, -0.4, 0.05]",
    "translation": "[100.0, -50.0, 3500.0]",
}


def _calibration_text(**changes: str) -> str:
    section = {**GOOD_SECTION, **changes}
    return "[cam_0]\n" + "".join(f"{k} = {v}\n" for k, v in section.items() if v)


@pytest.mark.parametrize("key", ["rotation", "translation", "distortions"])
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_non_finite_vector_names_the_camera_and_key(
        tmp_path: Path, key: str, value: str) -> None:
    path = tmp_path / "calibration.toml"
    vector = {"distortions": f"[0.0, {value}, 0.0, 0.0, 0.0]"}.get(key, f"[0.0, {value}, 1.0]")
    path.write_text(_calibration_text(**{key: vector}))
    with pytest.raises(InputError) as info:
        load_calibration(path)
    assert str(info.value) == f"{path}: [cam_0] {key} has a non-finite value ({value})"


@pytest.mark.parametrize("where", ["nan", "0.0, nan", "0.0, 0.0, nan"])
def test_a_non_finite_matrix_says_non_finite_not_focal_length(
        tmp_path: Path, where: str) -> None:
    path = tmp_path / "calibration.toml"
    row = where + ", 0.0" * (3 - len(where.split(",")))
    path.write_text(_calibration_text(matrix=f"[[{row}], [0.0, 769.0, 238.2], [0, 0, 1]]"))
    with pytest.raises(InputError) as info:
        load_calibration(path)
    assert str(info.value) == f"{path}: [cam_0] matrix has a non-finite value (nan)"


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"size": "[640.5, 480]"}, "[cam_0] size must be two positive whole numbers"),
        ({"size": "[0, 480]"}, "[cam_0] size must be two positive whole numbers"),
        ({"size": "[-640, 480]"}, "[cam_0] size must be two positive whole numbers"),
        ({"size": "[640, inf]"}, "[cam_0] size has a non-finite value (inf)"),
        ({"size": "['640', '480']"}, "[cam_0] size must have shape (2,)"),
        ({"rotation": "[true, 0.0, 0.0]"}, "[cam_0] rotation must have shape (3,)"),
        ({"translation": "[1e400, 0, 0]"}, "[cam_0] translation has a non-finite value (inf)"),
        ({"translation": f"[{10**400}, 0, 0]"}, "[cam_0] translation has a number too large"),
        ({"matrix": "[[769.0, 0, 321.5], [0, 769.0, 238.2], [0, 0, 2]]"},
         "[cam_0] matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"),
        ({"matrix": "[[769.0, 0, 321.5], [5, 769.0, 238.2], [0, 0, 1]]"},
         "[cam_0] matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"),
        ({"name": "3"}, "[cam_0] name must be a non-empty string"),
    ],
)
def test_a_bad_value_names_the_camera_and_key(
        tmp_path: Path, changes: dict[str, str], message: str) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text(_calibration_text(**changes))
    with pytest.raises(InputError) as info:
        load_calibration(path)
    assert str(info.value).startswith(f"{path}: {message}")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("cam_0 = 5\n", "cam_0 must be a table [cam_0]"),
        ("metadata = 'mm'\n" + _calibration_text(), "metadata must be a table [metadata]"),
        ('["cam_\u00b2"]\nsize = 1\n', "no [cam_N] sections"),
        ("a = " + "[" * 5000 + "\n", "malformed TOML"),
    ],
)
def test_a_bad_layout_names_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError) as info:
        load_calibration(path)
    assert str(info.value).startswith(f"{path}: {message}")
