"""The command line's contract (SPEC section 5): outputs, and bad input handled cleanly."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from openmocap.calibration.io import load_calibration, save_calibration
from openmocap.cli import main

PLUGIN = '''
import os

import cv2
import numpy as np

from openmocap.tracking.base import Detector
from openmocap.types import POIs


class MomentsDetector(Detector):
    """A researcher's detector: OpenCV components and plain binary centroids."""

    def detect(self, image):
        with open(os.environ["DETECTOR_LOG"], "a") as log:
            log.write("x")
        _, binary = cv2.threshold(image, self.settings.threshold, 255, cv2.THRESH_BINARY)
        n, _, stats, centroids = cv2.connectedComponentsWithStats(binary, connectivity=8)
        keep = (stats[1:, cv2.CC_STAT_AREA] >= 2) & (stats[1:, cv2.CC_STAT_AREA] < 2000)
        return POIs(centroids[1:][keep], stats[1:, cv2.CC_STAT_AREA][keep])
'''


def run(*args: str) -> tuple[int, str]:
    """Run the installed console script; returns (status, stderr)."""
    done = subprocess.run(["openmocap", *args], capture_output=True, text=True, timeout=300)
    return done.returncode, done.stderr


def outputs(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.suffix in (".trc", ".partial"))


def test_render_then_process_writes_the_trc_beside_the_take(small_take: Path) -> None:
    assert main(["process", str(small_take), "--quiet"]) == 0
    trc = small_take.with_name("walk.trc")
    assert trc.is_file() and outputs(small_take.parent) == ["walk.trc"]
    assert trc.read_text().startswith("PathFileType\t4\t(X/Y/Z)\t")


def test_detector_from_a_file_outside_the_package(small_take: Path, tmp_path: Path) -> None:
    plugin = tmp_path / "lab" / "my_detector.py"
    plugin.parent.mkdir()
    plugin.write_text(PLUGIN)
    log = tmp_path / "calls.log"
    env = {**os.environ, "DETECTOR_LOG": str(log)}
    out = tmp_path / "out.trc"
    done = subprocess.run(
        ["openmocap", "process", str(small_take), "-o", str(out), "--quiet",
         "--detector", f"{plugin}:MomentsDetector"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert len(log.read_text()) == 4 * 30  # every frame of every camera went through it
    assert out.is_file()


def test_detector_from_an_installed_entry_point(small_take: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    (site / "labdetectors").mkdir(parents=True)
    (site / "labdetectors" / "__init__.py").write_text(PLUGIN)
    dist = site / "labdetectors-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: labdetectors\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[openmocap.detectors]\nmoments = labdetectors:MomentsDetector\n"
    )
    log = tmp_path / "calls.log"
    env = {**os.environ, "DETECTOR_LOG": str(log), "PYTHONPATH": str(site)}
    done = subprocess.run(
        [sys.executable, "-m", "openmocap", "process", str(small_take), "-o",
         str(tmp_path / "o.trc"), "--quiet", "--detector", "moments"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert len(log.read_text()) == 4 * 30


RECONSTRUCTOR = '''
import json
import os

from openmocap.reconstruction.base import Reconstructor
from openmocap.reconstruction.tracking import TrackingReconstructor


class Wrapping(Reconstructor):
    """A researcher's reconstructor: the tracks one inside, told what the run tells it."""

    def __init__(self, calibration, settings=None):
        super().__init__(calibration, settings)
        self.inner = TrackingReconstructor(calibration, settings)

    def start(self, context):
        super().start(context)
        with open(os.environ["RECONSTRUCTOR_LOG"], "w") as log:
            json.dump({"rate": context.rate, "names": context.names,
                       "cameras": sorted(context.labels)}, log)
        self.inner.start(context)

    @property
    def names(self):
        return self.inner.names

    def reconstruct(self, views):
        return self.inner.reconstruct(views)
'''


def test_a_reconstructor_from_outside_the_package_is_given_the_labels(
        small_take: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    from openmocap.labels.labels_file import label_names, read_labels
    from openmocap.output.trc import read_trc

    plugin = tmp_path / "lab" / "my_reconstructor.py"
    plugin.parent.mkdir()
    plugin.write_text(RECONSTRUCTOR)
    log = tmp_path / "start.json"
    monkeypatch.setenv("RECONSTRUCTOR_LOG", str(log))
    ours, theirs = tmp_path / "ours.trc", tmp_path / "theirs.trc"
    assert main(["process", str(small_take), "-o", str(ours), "--quiet"]) == 0
    assert main(["process", str(small_take), "-o", str(theirs), "--quiet",
                 "--reconstructor", f"{plugin}:Wrapping"]) == 0
    told = json.loads(log.read_text())
    assert told["rate"] == 100.0 and told["cameras"] == ["cam0", "cam1", "cam2", "cam3"]
    assert told["names"] == label_names(read_labels(small_take / "labels.toml"))
    assert len(told["names"]) >= 20
    # Told the same labels, it names the same markers and finds them where ours does (the
    # rest may differ: ``process`` backfills the tracks reconstructor's first frames).
    mine, its = read_trc(ours), read_trc(theirs)
    n = len(told["names"])
    assert its.names[:n] == mine.names[:n] == told["names"]
    np.testing.assert_array_equal(its.xyz[:, :n], mine.xyz[:, :n])


def test_unknown_plugin_is_a_clear_error(small_take: Path) -> None:
    status, err = run("process", str(small_take), "--quiet", "--detector", "nonesuch")
    assert status == 2 and "plugins.detector: no detector named 'nonesuch'" in err
    assert outputs(small_take.parent) == []


def corrupt_png(take: Path) -> str:
    bad = take / "cam2" / "frame_000017.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nthis is not a PNG any more")
    return str(bad)


def drop_camera(take: Path) -> str:
    calibration = load_calibration(take / "calibration.toml")
    calibration.cameras = calibration.cameras[:3]
    save_calibration(calibration, take / "calibration.toml")
    return "has no camera 'cam3' of the take"


def empty_camera(take: Path) -> str:
    for png in (take / "cam1").glob("*.png"):
        png.unlink()
    return "take has no frames (camera 'cam1' is empty)"


def break_toml(name: str):
    def damage(take: Path) -> str:
        (take / name).write_text("[cam_0\nsize = ")
        return f"{take / name}: malformed TOML"
    return damage


def bad_label_value(take: Path) -> str:
    (take / "labels.toml").write_text(tomli_w.dumps({"cam0": {"Head": [1.0, "x"]}}))
    return "[cam0] Head must be [x, y]"


@pytest.mark.parametrize(
    "damage",
    [corrupt_png, drop_camera, empty_camera, break_toml("calibration.toml"),
     break_toml("labels.toml"), break_toml("take.toml"), bad_label_value],
    ids=["corrupt-png", "calibration-lacks-camera", "empty-camera", "calibration-toml",
         "labels-toml", "take-toml", "label-value"],
)
def test_bad_take_input(small_take: Path, damage) -> None:
    expected = damage(small_take)
    status, err = run("process", str(small_take), "--quiet")
    lines = err.strip().splitlines()
    assert status == 2
    assert len(lines) == 1 and expected in lines[0], err
    assert outputs(small_take.parent) == []


def test_missing_take(tmp_path: Path) -> None:
    status, err = run("process", str(tmp_path / "nope"), "--quiet")
    expected = f"openmocap: error: {tmp_path / 'nope'}: take folder not found"
    assert status == 2 and err.strip() == expected
    assert outputs(tmp_path) == []


def test_empty_take_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    status, err = run("process", str(tmp_path / "empty"), "--quiet")
    assert status == 2 and "take has no cameras" in err


def test_malformed_settings(small_take: Path, tmp_path: Path) -> None:
    settings = tmp_path / "settings.toml"
    settings.write_text("[detection]\nthreshold = 999\n")
    status, err = run("process", str(small_take), "--settings", str(settings), "--quiet")
    assert status == 2 and f"{settings}: detection.threshold must be 0-255" in err
    assert outputs(small_take.parent) == []


def test_malformed_bvh_skeleton(small_take: Path, tmp_path: Path) -> None:
    bvh = tmp_path / "bad.bvh"
    bvh.write_text("HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0\n")
    status, err = run("process", str(small_take), "--skeleton", str(bvh), "--quiet")
    assert status == 2 and str(bvh) in err and len(err.strip().splitlines()) == 1
    assert outputs(small_take.parent) == []


def test_labels_outside_the_skeleton(small_take: Path, tmp_path: Path) -> None:
    names = tmp_path / "names.txt"
    names.write_text("Head\nNeck\n")
    status, err = run("process", str(small_take), "--names", str(names), "--quiet")
    assert status == 2 and f"is not a name in {names}" in err


def test_malformed_bvh_motion_leaves_no_take(tmp_path: Path) -> None:
    bvh = tmp_path / "bad.bvh"
    bvh.write_text("HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition\n")
    status, err = run("render", str(tmp_path / "take"), "--motion", str(bvh), "--quiet")
    assert status == 2 and str(bvh) in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.bvh"]


def test_unwritable_output_folder(small_take: Path, tmp_path: Path) -> None:
    status, err = run("process", str(small_take), "-o", str(tmp_path / "no" / "x.trc"), "--quiet")
    assert status == 2 and "output folder does not exist" in err


def test_help_on_every_subcommand() -> None:
    for command in ("render", "process", "demo"):
        done = subprocess.run(["openmocap", command, "--help"], capture_output=True, text=True)
        assert done.returncode == 0 and "usage: openmocap" in done.stdout


def test_rendered_calibration_is_the_truth(small_take: Path) -> None:
    calibration = load_calibration(small_take / "calibration.toml")
    truth = np.load(small_take / "ground_truth.npz")
    cam = calibration.cameras[0]
    visible = truth["visible"][0, 0]
    np.testing.assert_allclose(
        cam.project(truth["xyz"][0][visible]), truth["pixels"][0, 0][visible], atol=1e-6
    )
