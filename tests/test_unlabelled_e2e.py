"""Markers without clicks, end to end: an 8-camera take of a real gait trial, no labels.

The take is walking2.c3d's busy frames (the subject inside the volume), rendered by 8 cameras
with clutter and body occlusion, processed with its true calibration and no labels: every
marker must be found by cross-camera correspondence and tracked in 3D, then named from a
template (the take's own first frame, and a frame of another trial of the same marker set).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.calibration.io import save_calibration
from openmocap.cli import main
from openmocap.evaluation import evaluate_tracks
from openmocap.motion.sources import load_motion, trim_missing
from openmocap.output.trc import read_trc, write_trc
from openmocap.synthetic.rig import make_rig
from openmocap.synthetic.take import load_ground_truth, render_take
from openmocap.types import MarkerTable

FRAMES = 120  # of the template runs (the plain run takes all 166 busy frames)


@pytest.fixture(scope="module")
def take(fixtures: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    motion = trim_missing(load_motion(fixtures / "opensim" / "walking2.c3d"), 0.9)
    return render_take(tmp_path_factory.mktemp("unlabelled") / "walking2", motion,
                       n_cameras=8, rate=100.0, seed=0)


@pytest.fixture(scope="module")
def tracked(take: Path) -> Path:
    out = take.with_name("walking2.trc")
    assert main(["process", str(take), "-o", str(out), "--no-labels", "--quiet"]) == 0
    return out


def test_every_marker_is_found_and_tracked(take: Path, tracked: Path) -> None:
    report = evaluate_tracks(take, tracked)
    print(report.summary())
    assert all(name.startswith("M") for name in report.names)  # nothing was labelled
    assert report.reconstructed_fraction >= 0.97  # within 5 mm, of what 2 cameras saw
    assert report.median_error_mm <= 1.0
    assert report.ghost_fraction <= 0.01
    assert report.switches_per_1000 <= 1.0


def test_names_from_the_takes_own_first_frame(take: Path, tmp_path: Path) -> None:
    truth = load_ground_truth(take)
    template = tmp_path / "first.trc"
    write_trc(template, MarkerTable(truth.names, truth.xyz[:1], truth.rate, "mm"))
    out = tmp_path / "named.trc"
    assert main(["process", str(take), "-o", str(out), "--no-labels", "--quiet",
                 "--frames", str(FRAMES), "--template", str(template)]) == 0
    report = evaluate_tracks(take, out)
    print(f"own first frame: names right {100 * report.name_accuracy():.1f} %")
    assert report.name_accuracy() >= 0.95
    assert set(truth.names) <= set(report.names)


def test_names_from_another_trial_in_another_pose(fixtures: Path, take: Path,
                                                  tmp_path: Path) -> None:
    other = fixtures / "opensim" / "test_walking.c3d"  # same marker set, less the head
    out = tmp_path / "named.trc"
    assert main(["process", str(take), "-o", str(out), "--no-labels", "--quiet",
                 "--frames", str(FRAMES), "--template", str(other),
                 "--template-frame", "500"]) == 0
    report = evaluate_tracks(take, out)
    template_names = read_trc(out).names
    known = [n for n in template_names if not n.startswith("M")]
    print(f"another trial: names right {100 * report.name_accuracy(known):.1f} %")
    assert len(known) == 40
    assert report.name_accuracy(known) >= 0.95


def outputs(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".trc" in p.name)


def test_a_template_of_another_marker_set_is_refused(fixtures: Path, take: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    static = fixtures / "opensim" / "subject01_static.trc"  # other markers, other names
    out = tmp_path / "named.trc"
    status = main(["process", str(take), "-o", str(out), "--no-labels", "--quiet",
                   "--frames", "60", "--template", str(static)])
    err = capsys.readouterr().err
    assert status == 2
    assert "its markers do not fit the take's" in err and str(static) in err
    assert outputs(tmp_path) == []  # no file with wrong names


def test_a_calibration_of_another_rig_is_refused(take: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    truth = load_ground_truth(take)
    other = make_rig(8, truth.xyz, seed=7)  # same cameras' names, placed elsewhere
    save_calibration(other, tmp_path / "other.toml")
    out = tmp_path / "out.trc"
    status = main(["process", str(take), "-o", str(out), "--no-labels", "--quiet",
                   "--calibration", str(tmp_path / "other.toml")])
    err = capsys.readouterr().err
    assert status == 2
    assert "does not fit the take" in err and "another rig" in err
    assert not out.exists() and not out.with_name("out.trc.partial").exists()


def test_labels_name_the_tracks_they_were_clicked_on(take: Path, tmp_path: Path) -> None:
    # With the take's labels.toml (frame 0 clicks), the same tracks carry the clicked names.
    out = tmp_path / "labelled.trc"
    assert main(["process", str(take), "-o", str(out), "--quiet", "--frames", "60"]) == 0
    report = evaluate_tracks(take, out)
    named = [j for j, n in enumerate(report.names) if not n.startswith("M")]
    assert len(named) >= 40
    sampled = np.isfinite(report.distance[:, named])
    true = np.array(report.true_names)[np.maximum(report.nearest[:, named], 0)]
    right = true == np.array(report.names)[named][None, :]
    assert right[sampled].mean() >= 0.999  # a named sample is that marker
    assert report.name_accuracy([report.names[j] for j in named]) >= 0.9
