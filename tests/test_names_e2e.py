"""Names that stick, end to end: rendered takes through ``openmocap process``.

- a fast, hopping motion (CMU 131_02 at twice its speed) named from its frame-0 labels;
- an OpenSim gait trial with no labels at all, named by a model learned from another
  trial of the same lab (``openmocap model learn``), on an 8-camera rig with clutter;
- models that do not fit the take.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.cli import main
from openmocap.evaluation import evaluate_tracks, score_naming
from openmocap.labels.model import load_model
from openmocap.output.trc import read_trc

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


@pytest.fixture(scope="module")
def hop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    take = tmp_path_factory.mktemp("hop") / "hop"
    assert main(["render", str(take), "--motion", str(FIXTURES / "cmu" / "131_02_excerpt.bvh"),
                 "--speed", "2", "--cameras", "4", "--quiet"]) == 0
    return take


@pytest.fixture(scope="module")
def gait(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("gait")
    model = folder / "subject.toml"
    assert main(["model", "learn", str(FIXTURES / "opensim" / "walking2_excerpt.trc"),
                 "-o", str(model), "--quiet"]) == 0
    take = folder / "trial"
    assert main(["render", str(take), "--motion",
                 str(FIXTURES / "opensim" / "test_walking_excerpt.trc"), "--cameras", "8",
                 "--quiet"]) == 0
    return take, model


def test_a_fast_take_keeps_its_labels_through_occlusion(hop: Path, tmp_path: Path) -> None:
    out = tmp_path / "hop.trc"
    assert main(["process", str(hop), "-o", str(out), "--quiet"]) == 0
    score = score_naming(hop, out)
    print(score.summary())
    assert score.wrong_fraction <= 0.001  # a wrong name is worse than a lost one
    assert score.coverage >= 0.85
    labels = set(read_trc(out).names) - {n for n in read_trc(out).names if n.startswith("M")}
    # Without the naming pass (the tracker's columns as they were) a third fewer are named.
    assert len(read_trc(out).names) <= len(labels) + 15
    # --unnamed drop: the file's columns are the labelled markers, nothing else.
    dropped = tmp_path / "dropped.trc"
    assert main(["process", str(hop), "-o", str(dropped), "--unnamed", "drop", "--quiet"]) == 0
    table = read_trc(dropped)
    assert set(table.names) == labels
    np.testing.assert_array_equal(table.xyz, read_trc(out).xyz[:, :len(table.names)])


@pytest.mark.parametrize(("seed", "frames", "wrong"), [(0, 100, 0.001), (2, 300, 0.001),
                                                      (3, 300, 0.002)])
def test_three_cameras_give_no_wrong_names(seed: int, frames: int, wrong: float,
                                           tmp_path: Path) -> None:
    """Regressions of three-camera walks: a toe and an ankle swapped from frame 80 on (a
    swap told by partners seen together for a few frames only: 2.0 % wrong); the right hip
    named left for a second (the left one, with fewer partners to fit, beat the tracker's
    name: 0.76 %); a wrist seen by one camera, its label followed in 2D onto the hip's POI
    beside it, which took the labelled hip's track (2.8 %)."""
    take = tmp_path / "walk"
    assert main(["render", str(take), "--cameras", "3", "--frames", str(frames), "--seed",
                 str(seed), "--quiet"]) == 0
    out = tmp_path / "walk.trc"
    assert main(["process", str(take), "-o", str(out), "--quiet"]) == 0
    score = score_naming(take, out)
    print(score.summary())
    assert score.wrong_fraction <= wrong
    assert score.coverage >= 0.85


def test_a_model_names_a_take_without_labels(gait: tuple[Path, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    take, model = gait
    out = tmp_path / "trial.trc"
    assert main(["process", str(take), "-o", str(out), "--model", str(model), "--no-labels",
                 "--quiet"]) == 0
    score = score_naming(take, out)
    tracks = evaluate_tracks(take, out)
    print(score.summary(), tracks.summary())
    assert score.coverage >= 0.99 and score.wrong_fraction <= 0.001
    assert tracks.ghost_fraction <= 0.005
    # The model has head markers the trial lacks: named in the warning, columns kept empty.
    err = capsys.readouterr().err
    assert "never found: RFHD, RBHD, LFHD, LBHD" in err
    assert read_trc(out).names[:len(load_model(model))] == load_model(model).names


def test_a_model_of_another_marker_set_is_refused(gait: tuple[Path, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from openmocap.motion.sources import default_motion
    from openmocap.output.trc import write_trc

    take, _ = gait
    cmu = tmp_path / "cmu.trc"
    write_trc(cmu, default_motion().table)
    other = tmp_path / "cmu.toml"
    assert main(["model", "learn", str(cmu), "-o", str(other), "--quiet"]) == 0
    out = tmp_path / "wrong.trc"
    assert main(["process", str(take), "-o", str(out), "--model", str(other), "--no-labels",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cmu.toml" in err[0] and "of the model's 28 markers fit" in err[0]
    assert not out.exists() and not list(tmp_path.glob("wrong.trc*"))


def test_model_learn_refuses_what_names_no_markers(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "learn", str(tmp_path / "missing.trc"), "-o",
                 str(tmp_path / "m.toml")]) == 2
    assert "missing.trc" in capsys.readouterr().err
    assert main(["model", "learn", str(FIXTURES), "-o", str(tmp_path / "m.toml")]) == 2
    assert not (tmp_path / "m.toml").exists()
