"""Motion sources: BVH, C3D and TRC files to markers in mm with Z up, and resampling."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.labels.bvh import read_bvh
from openmocap.motion import (
    Motion,
    default_motion,
    guess_up,
    load_motion,
    resample,
    trim_missing,
    z_up,
)
from openmocap.motion.bvh_markers import CMU_SCALE, motion_from_bvh
from openmocap.skeleton import forward_kinematics
from openmocap.types import MarkerTable


def test_bvh_markers_at_joints_and_end_sites(fixtures: Path) -> None:
    path = fixtures / "cmu" / "131_01.bvh"
    motion = load_motion(path)
    assert isinstance(motion, Motion) and motion.units == "mm" and motion.rate == 120.0
    assert motion.xyz.shape == (994, 28, 3)
    # Zero-offset joints coincide with their parent for the whole take and are dropped.
    for dropped in ("LHipJoint", "RHipJoint", "lowerback", "lowerneck", "LeftCollar", "lhand",
                    "LThumb"):
        assert dropped not in motion.names
    for kept in ("Hips", "LeftHip", "LeftToe_End", "Head_End", "LThumb_End", "RFingers_End"):
        assert kept in motion.names
    # Millimetres, Z up: bvh (x, y, z) -> (x, -z, y) times 25.4 / 0.45.
    bvh = read_bvh(path)
    raw = forward_kinematics(bvh.skeleton, bvh.motion)
    head = bvh.skeleton.index("Head_End")
    expected = raw[:, head][:, [0, 2, 1]] * [1, -1, 1] * CMU_SCALE
    np.testing.assert_allclose(motion.xyz[:, motion.names.index("Head_End")], expected)
    assert CMU_SCALE == pytest.approx(56.444, abs=1e-3)
    heights = motion.xyz[..., 2]
    assert -50 < heights.min() < 50  # the feet reach the floor
    assert 1350 < heights[:, motion.names.index("Head_End")].max() < 1900


def test_bvh_bones_join_kept_markers(fixtures: Path) -> None:
    motion = load_motion(fixtures / "cmu" / "131_01.bvh")
    names = motion.names
    bones = {(names[a], names[b]) for a, b in motion.bones}
    assert ("Hips", "LeftHip") in bones  # through the dropped LHipJoint
    assert ("LeftWrist", "LFingers") in bones  # through the dropped lhand
    assert ("LeftWrist", "LThumb_End") in bones  # through the dropped LThumb
    assert ("Chest2", "LeftShoulder") in bones  # through the dropped LeftCollar
    assert len(bones) == len(names) - 1  # still a tree
    lengths = np.linalg.norm(motion.xyz[:, motion.bones[:, 0]] - motion.xyz[:, motion.bones[:, 1]],
                             axis=-1)
    assert (lengths.min(axis=0) > 10).all()
    np.testing.assert_allclose(lengths.std(axis=0), 0, atol=1e-6)


def test_bvh_scale_is_a_parameter(fixtures: Path) -> None:
    path = fixtures / "cmu" / "131_01.bvh"
    cmu = load_motion(path)
    inches = load_motion(path, scale=1 / 0.45)
    assert inches.names == cmu.names
    np.testing.assert_allclose(inches.xyz * 25.4, cmu.xyz)
    with pytest.raises(InputError, match="scale"):
        load_motion(path, scale=-1.0)


def test_coincide_tolerance(fixtures: Path) -> None:
    bvh = read_bvh(fixtures / "cmu" / "131_01.bvh")
    every = motion_from_bvh(bvh, coincide_mm=-1.0)
    assert len(every.names) == 38


def test_c3d(fixtures: Path) -> None:
    path = fixtures / "opensim" / "test_walking.c3d"
    motion = load_motion(path)
    assert motion.bones is None and motion.units == "mm" and motion.rate == 250.0
    assert motion.xyz.shape == (806, 40, 3)
    raw = ezc3d.c3d(str(path))
    assert motion.names == [s.strip() for s in raw["parameters"]["POINT"]["LABELS"]["value"]]
    missing = np.isnan(motion.xyz).any(axis=-1)
    assert 0.1 < missing.mean() < 0.6  # walks in and out of the volume
    np.testing.assert_array_equal(np.isnan(motion.xyz).all(axis=-1), missing)
    points = raw["data"]["points"][:3].transpose(2, 1, 0)
    np.testing.assert_allclose(motion.xyz[~missing], points[~missing])
    assert guess_up(motion.xyz) == "z"


def test_trc_matches_the_same_data_as_c3d(fixtures: Path) -> None:
    c3d = load_motion(fixtures / "opensim" / "test_walking.c3d")
    trc = load_motion(fixtures / "opensim" / "test_walking.trc")
    assert trc.names == c3d.names and trc.rate == pytest.approx(250.0)
    assert trc.xyz.shape == c3d.xyz.shape
    both = np.isfinite(trc.xyz).all(axis=-1) & np.isfinite(c3d.xyz).all(axis=-1)
    assert both.mean() > 0.5
    np.testing.assert_allclose(trc.xyz[both], c3d.xyz[both], atol=1e-3)
    # The TRC writes missing markers as 0 0 0: they come back missing.
    np.testing.assert_array_equal(np.isfinite(trc.xyz), np.isfinite(c3d.xyz))


def test_trc_in_metres_becomes_millimetres(fixtures: Path) -> None:
    motion = load_motion(fixtures / "opensim" / "exampleFormat.trc", up="z")
    assert motion.units == "mm" and motion.xyz.shape[1] == 3
    assert np.nanmax(np.abs(motion.xyz)) > 10  # metres became mm


def test_up_axis_guess_and_rotation() -> None:
    rng = np.random.default_rng(0)
    # A rough standing body, Z up: 20 markers, feet at 0, most markers high.
    body = np.column_stack([rng.uniform(-150, 150, 20), rng.uniform(-100, 100, 20),
                            np.r_[0, 0, 50, 60, rng.uniform(800, 1750, 16)]])
    frames = body[None] + np.linspace(0, 1000, 30)[:, None, None] * [1, 0, 0]
    assert guess_up(frames) == "z"
    for up, turn in [("y", [[1, 0, 0], [0, 0, 1], [0, -1, 0]]),
                     ("-x", [[0, 0, -1], [0, 1, 0], [1, 0, 0]])]:
        rotated = frames @ np.array(turn, float).T
        assert guess_up(rotated) == up
        back = z_up(rotated, up)
        np.testing.assert_allclose(np.ptp(back[..., 2], axis=1), np.ptp(frames[..., 2], axis=1))
        assert np.linalg.det(np.array(turn, float)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="up axis"):
        z_up(frames, "w")


def test_resample_is_linear_and_keeps_gaps() -> None:
    xyz = np.zeros((5, 2, 3))
    xyz[:, 0, 0] = [0.0, 10.0, 20.0, 30.0, 40.0]
    xyz[:, 1, 1] = [1.0, 2.0, 3.0, 4.0, 5.0]
    xyz[2, 1] = np.nan
    table = MarkerTable(["a", "b"], xyz, 10.0)
    up = resample(table, 20.0)
    assert isinstance(up, MarkerTable) and up.rate == 20.0 and up.n_frames == 9
    np.testing.assert_allclose(up.xyz[:, 0, 0], np.arange(9) * 5.0)
    b = up.xyz[:, 1, 1]
    np.testing.assert_allclose(b[[0, 1, 2, 6, 7, 8]], [1.0, 1.5, 2.0, 4.0, 4.5, 5.0])
    assert np.isnan(b[3:6]).all()
    down = resample(table, 4.0)  # 0, 0.25 s: frames 0 and 2.5
    assert down.n_frames == 2
    np.testing.assert_allclose(down.xyz[:, 0, 0], [0.0, 25.0])
    motion = resample(Motion(table, np.array([[0, 1]])), 20.0)
    assert isinstance(motion, Motion) and motion.bones.tolist() == [[0, 1]]


def test_resample_bvh_to_100_hz(fixtures: Path) -> None:
    motion = load_motion(fixtures / "cmu" / "131_01.bvh")
    at100 = resample(motion, 100.0)
    assert at100.n_frames == int((994 - 1) / 120 * 100) + 1
    np.testing.assert_allclose(at100.xyz[0], motion.xyz[0])
    # 0.06 s is frame 7.2 at 120 Hz.
    np.testing.assert_allclose(at100.xyz[6], 0.8 * motion.xyz[7] + 0.2 * motion.xyz[8])


def test_trim_missing_drops_empty_ends(fixtures: Path) -> None:
    motion = load_motion(fixtures / "opensim" / "walking2.c3d")
    trimmed = trim_missing(motion)
    fraction = np.isfinite(trimmed.xyz).all(axis=-1).mean(axis=1)
    assert fraction[0] >= 0.5 and fraction[-1] >= 0.5
    assert trimmed.n_frames < motion.n_frames / 2 + 200


def test_packaged_motion() -> None:
    motion = default_motion()
    assert motion.n_frames == 400 and motion.rate == 120.0 and len(motion.names) == 28
    assert motion.bones is not None and len(motion.bones) == 27
    path = Path(motion.source)
    assert path.stat().st_size < 250_000
    readme = (path.parent / "README.md").read_text()
    assert "obtained from mocap.cs.cmu.edu" in readme and "NSF EIA-0196217" in readme
    walked = np.ptp(motion.xyz[:, motion.names.index("Hips"), :2], axis=0)
    assert np.hypot(*walked) > 1500


@pytest.mark.parametrize("name", ["x.fbx", "none.bvh", "none.c3d", "none.trc"])
def test_bad_paths(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    if name.endswith(".fbx"):
        path.write_text("hello")
    with pytest.raises(InputError, match=name):
        load_motion(path)


@pytest.mark.parametrize("name", ["bad.c3d", "bad.trc", "bad.bvh"])
def test_malformed_files(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(b"this is not motion data\n" * 20)
    with pytest.raises(InputError) as err:
        load_motion(path)
    assert name in str(err.value) and "\n" not in str(err.value)
