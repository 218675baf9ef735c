"""A take with faults in it: frames missing, of the wrong size, cameras of uneven length,
labels off the image, ``--frames`` past the end. Each is named, never silently wrong."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from openmocap.cli import main
from openmocap.evaluation import evaluate_take


@pytest.fixture(scope="module")
def take_source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from openmocap.synthetic.take import render_take

    return render_take(tmp_path_factory.mktemp("faults") / "take", n_cameras=3, n_frames=60)


@pytest.fixture
def take(take_source: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(take_source, tmp_path / "take"))


def process(take: Path, *extra: str) -> tuple[int, Path]:
    out = take.with_name(take.name + ".trc")
    return main(["process", str(take), "-o", str(out), "--quiet", *extra]), out


def test_a_missing_frame_file_is_a_frame_that_camera_did_not_deliver(take: Path, capsys):
    status, out = process(take)
    assert status == 0
    whole = evaluate_take(take, out)
    (take / "cam1" / "frame_000030.png").unlink()
    status, out = process(take)
    err = capsys.readouterr().err
    assert status == 0
    assert "frame files missing" in err and "cam1 1 (frame 30)" in err
    gapped = evaluate_take(take, out)
    # Matched by number, cam1 stays in step: the error stays what it was (by position it was
    # one frame late for the rest of the take: 95th percentile 0.3 -> 9 mm).
    assert len(gapped.errors) == len(whole.errors) == 60
    assert gapped.p95_error_mm < 2 * whole.p95_error_mm + 0.1


def test_a_frame_named_without_its_number_is_bad_input(take: Path, capsys):
    (take / "cam0" / "frame_000003.png").rename(take / "cam0" / "frame_x3.png")
    status, _ = process(take)
    assert status == 2
    assert "frame_x3.png: a frame file is named frame_NNNNNN.png" in capsys.readouterr().err


def test_cameras_of_uneven_length_are_cut_with_a_warning(take: Path, capsys):
    for i in range(50, 60):
        (take / "cam2" / f"frame_{i:06d}.png").unlink()
    status, out = process(take)
    assert status == 0
    assert "cameras have different lengths (cam0 60, cam1 60, cam2 50 frames): the take ends " \
        "at 50" in capsys.readouterr().err
    assert len(evaluate_take(take, out).errors) == 50


def test_frames_past_the_end_are_said(take: Path, capsys):
    status, _ = process(take, "--frames", "500")
    assert status == 0
    assert "--frames 500 is past the take's end: it has 60" in capsys.readouterr().err


def test_a_camera_of_another_size_than_its_calibration_is_bad_input(take: Path, capsys):
    for png in (take / "cam1").glob("*.png"):
        image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(png), cv2.resize(image, (800, 600)))
    status, out = process(take)
    err = capsys.readouterr().err
    assert status == 2 and not out.exists()
    assert "cam1: frames are 800x600 px" in err and "says cam1 is 640x480" in err


def test_one_frame_of_another_size_is_bad_input_naming_it(take: Path, capsys):
    bad = take / "cam0" / "frame_000020.png"
    cv2.imwrite(str(bad), np.zeros((100, 100), np.uint8))
    status, out = process(take)
    err = capsys.readouterr().err
    assert status == 2 and not out.exists()
    assert err.count("\n") == 1 and "frame_000020.png: frame is 100x100 px" in err
    assert "Traceback" not in err


def test_labels_outside_the_image_are_named(take: Path, capsys):
    labels = (take / "labels.toml").read_text()
    (take / "labels.toml").write_text(labels + "\n[cam2]\nFarAway = [900.0, 20.0]\n"
                                      if "[cam2]" not in labels else
                                      labels.replace("[cam2]", "[cam2]\nFarAway = [900.0, 20.0]"))
    status, _ = process(take)
    assert status == 0
    assert "labels outside the image name no marker: FarAway (cam2: 900, 20)" in \
        capsys.readouterr().err


def test_render_says_when_the_motion_is_shorter_than_frames(tmp_path: Path, capsys):
    status = main(["render", str(tmp_path / "short"), "--cameras", "1", "--frames", "2000",
                   "--speed", "8", "--quiet"])
    assert status == 0
    err = capsys.readouterr().err
    assert "--frames 2000: the motion lasts 42 frames at 100 Hz and speed 8; rendered 42" in err
