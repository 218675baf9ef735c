"""The marker-set model: learned from named markers, saved and read back as TOML."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.labels.model import MarkerModel, load_model
from openmocap.motion.sources import default_motion
from openmocap.reconstruction.rigid import rigid_fit

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def test_a_model_learns_which_markers_share_a_segment() -> None:
    walk = default_motion()  # CMU 131_01: markers at the skeleton's joints
    model = MarkerModel([])
    model.learn(walk.names, walk.xyz)
    assert model.frames == walk.n_frames and set(model.names) == set(walk.names)
    # A bone keeps its length: the knee is rigid with the hip and the ankle of its leg...
    assert {"LeftHip", "LeftAnkle"} <= set(model.partners("LeftKnee"))
    # ...and not with the other leg, or across the knee.
    assert "RightKnee" not in model.partners("LeftKnee")
    assert "LeftAnkle" not in model.partners("LeftHip")
    mean, std = model.statistics()
    i, j = model.index["LeftKnee"], model.index["LeftAnkle"]
    shin = np.linalg.norm(walk.xyz[:, i] - walk.xyz[:, j], axis=1)
    assert mean[i, j] == pytest.approx(np.nanmean(shin)) and std[i, j] < 0.01


def test_a_model_learns_frame_by_frame_as_a_live_session_does() -> None:
    walk = default_motion()
    whole, live = MarkerModel([]), MarkerModel(walk.names[:5])
    whole.learn(walk.names, walk.xyz[:40])
    for frame in walk.xyz[:40]:
        live.update(walk.names, frame)
    live = live.reindexed(whole.names)
    np.testing.assert_array_equal(live.n, whole.n)
    np.testing.assert_allclose(live.statistics()[0], whole.statistics()[0], equal_nan=True)


def test_a_saved_model_reads_back_the_same(tmp_path: Path) -> None:
    from openmocap.output.trc import read_trc

    table = read_trc(FIXTURES / "opensim" / "walking2_excerpt.trc")
    model = MarkerModel([])
    model.learn(table.names, table.xyz)
    model.save(tmp_path / "subject.toml")
    again = load_model(tmp_path / "subject.toml")
    assert again.names == model.names
    off = ~np.eye(len(model), dtype=bool)  # pairs (a marker with itself is not saved)
    np.testing.assert_array_equal(again.n[off], model.n[off])
    for a, b in zip(again.statistics(), model.statistics(), strict=True):
        np.testing.assert_allclose(a[off], b[off], atol=1e-3, equal_nan=True)
    np.testing.assert_allclose(again.pose, model.pose, atol=1e-3, equal_nan=True)
    assert (again.rigid() == model.rigid()).all()


@pytest.mark.parametrize(("text", "says"), [
    ("version = 1\nmarkers = 'A'\n", "not a marker model"),
    ("version = 2\nmarkers = ['A', 'B']\n", "not a marker model"),
    ("version = 1\nmarkers = ['A', 'A']\n", "not a marker model"),
    ("version = 1\nmarkers = ['A', 'B']\n[[pair]]\na = 'A'\nb = 'C'\n", "pair"),
    ("version = 1\nmarkers = ['A', 'B']\n[[pair]]\na = 'A'\nb = 'B'\nn = 3\nmean_mm = nan\n"
     "std_mm = 1.0\nmin_mm = 1.0\nmax_mm = 2.0\n", "impossible"),
    ("version = 1\nmarkers = ['A', 'B']\n[pose_mm]\nA = [1, 2]\n", "pose_mm.A"),
    ("version = 1\nmarkers = [", "malformed TOML"),
])
def test_a_bad_model_file_is_refused_with_its_name(tmp_path: Path, text: str, says: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=says) as err:
        load_model(path)
    assert "bad.toml" in str(err.value)


def test_rigid_fit_finds_the_motion_and_leaves_out_what_has_no_weight() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    src = rng.normal(size=(6, 5, 3)) * 100
    R = Rotation.random(6, random_state=4).as_matrix()
    t = rng.normal(size=(6, 3)) * 1000
    dst = np.einsum("fij,fpj->fpi", R, src) + t[:, None]
    weight = np.ones((6, 5))
    dst[:, 4] = np.nan  # a marker not seen
    weight[:, 4] = 0
    R2, t2, spread = rigid_fit(src, dst, weight)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-6)
    assert np.allclose(np.linalg.det(R2), 1.0) and (spread[:, 1] > 0).all()
    # A mirror image is never fitted by a rotation.
    mirrored = src * np.array([-1.0, 1.0, 1.0])
    R3, t3, _ = rigid_fit(src, mirrored)
    assert np.allclose(np.linalg.det(R3), 1.0)
    assert np.abs(np.einsum("fij,fpj->fpi", R3, src) + t3[:, None] - mirrored).max() > 10
