"""The BVH reader and writer, and forward kinematics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.labels.bvh import BVH, read_bvh, write_bvh
from openmocap.skeleton import Joint, Skeleton, forward_kinematics

TINY = """HIERARCHY
ROOT Root
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Arm
  {
    OFFSET 2 0 0
    CHANNELS 3 Xrotation Zrotation Yrotation
    End Site
    {
      OFFSET 0 3 0
    }
  }
  JOINT Slider
  {
    OFFSET 0 0 5
    CHANNELS 2 Yposition Xrotation
  }
}
MOTION
Frames: 2
Frame Time: .01
0 0 0 0 0 0 0 0 0 0 0
10 20 30 90 0 0 90 0 0 7 0
"""


def write(tmp_path: Path, text: str, name: str = "x.bvh") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_reads_cmu_131_01(fixtures: Path) -> None:
    bvh = read_bvh(fixtures / "cmu" / "131_01.bvh")
    skeleton = bvh.skeleton
    assert len(skeleton) == 38
    assert sum(j.is_end_site for j in skeleton.joints) == 7
    assert bvh.motion.shape == (994, 96) and bvh.n_frames == 994
    assert bvh.frame_time == pytest.approx(0.0083333) and bvh.rate == 120.0
    assert skeleton.names[:3] == ["Hips", "LHipJoint", "LeftHip"]
    assert "LeftToe_End" in skeleton.names and "Head_End" in skeleton.names
    assert skeleton.joints[0].channels[:3] == ["Xposition", "Yposition", "Zposition"]
    shoulder = skeleton.joints[skeleton.index("LeftShoulder")]
    assert shoulder.channels == ["Zrotation", "Xrotation", "Yrotation"]
    np.testing.assert_allclose(shoulder.offset, [3.05381, 1.47088, -0.01697])
    assert skeleton.parents[skeleton.index("LeftHip")] == skeleton.index("LHipJoint")
    assert skeleton.children(0) == [skeleton.index(n) for n in ("LHipJoint", "RHipJoint",
                                                                "lowerback")]
    np.testing.assert_allclose(bvh.motion[0, :4], [5.2300, 16.9002, -33.8986, -5.4029])
    np.testing.assert_allclose(bvh.motion[-1, -1], float(
        (fixtures / "cmu" / "131_01.bvh").read_text().split()[-1]))


def test_bone_lengths_are_constant_over_the_motion(fixtures: Path) -> None:
    bvh = read_bvh(fixtures / "cmu" / "131_01.bvh")
    positions = forward_kinematics(bvh.skeleton, bvh.motion)
    assert positions.shape == (994, 38, 3)
    bones = np.array(bvh.skeleton.bones())
    lengths = np.linalg.norm(positions[:, bones[:, 1]] - positions[:, bones[:, 0]], axis=-1)
    expected = np.linalg.norm(bvh.skeleton.offsets[bones[:, 1]], axis=1)
    np.testing.assert_allclose(lengths, np.broadcast_to(expected, lengths.shape), atol=1e-9)
    np.testing.assert_allclose(positions[:, 0], bvh.motion[:, :3])


def test_forward_kinematics_by_hand(tmp_path: Path) -> None:
    bvh = read_bvh(write(tmp_path, TINY))
    assert bvh.skeleton.names == ["Root", "Arm", "Arm_End", "Slider"]
    p = forward_kinematics(bvh.skeleton, bvh.motion)
    # Frame 0, rest pose: offsets add up.
    np.testing.assert_allclose(p[0], [[1, 2, 3], [3, 2, 3], [3, 5, 3], [1, 2, 8]])
    # Frame 1: the root moves by (10, 20, 30) and turns 90 degrees about Z (x -> y, y -> -x);
    # the arm turns 90 degrees about its X, taking its end site (0, 3, 0) to (0, 0, 3).
    root = np.array([11.0, 22.0, 33.0])
    arm = root + [0.0, 2.0, 0.0]
    end = arm + [0.0, 0.0, 3.0]
    # The slider's Yposition channel (7) replaces its offset's y: local (0, 7, 5) -> (-7, 0, 5).
    slider = root + [-7.0, 0.0, 5.0]
    np.testing.assert_allclose(p[1], [root, arm, end, slider], atol=1e-12)


def test_rotation_order_follows_the_channels() -> None:
    joints = [Joint("a", -1, [0, 0, 0], ["Xrotation", "Zrotation"]), Joint("b", 0, [1, 0, 0])]
    other = [Joint("a", -1, [0, 0, 0], ["Zrotation", "Xrotation"]), Joint("b", 0, [1, 0, 0])]
    motion = np.array([[90.0, 90.0]])
    # Rx(90) Rz(90) (1,0,0) = Rx(90) (0,1,0) = (0,0,1); Rz(90) Rx(90) (1,0,0) = (0,1,0).
    np.testing.assert_allclose(forward_kinematics(Skeleton(joints), motion)[0, 1], [0, 0, 1],
                               atol=1e-12)
    np.testing.assert_allclose(forward_kinematics(Skeleton(other), motion)[0, 1], [0, 1, 0],
                               atol=1e-12)


def test_write_then_read_round_trip(fixtures: Path, tmp_path: Path) -> None:
    bvh = read_bvh(fixtures / "cmu" / "131_01.bvh")
    cut = BVH(bvh.skeleton, bvh.frame_time, bvh.motion[100:110])
    write_bvh(tmp_path / "cut.bvh", cut)
    back = read_bvh(tmp_path / "cut.bvh")
    assert back.skeleton.names == bvh.skeleton.names
    assert [j.channels for j in back.skeleton.joints] == [j.channels for j in bvh.skeleton.joints]
    np.testing.assert_allclose(back.skeleton.offsets, bvh.skeleton.offsets, atol=5e-6)
    np.testing.assert_allclose(back.motion, cut.motion, atol=5e-5)
    assert back.rate == 120.0


def test_braces_on_the_same_line_and_blank_lines(tmp_path: Path) -> None:
    text = ("HIERARCHY\nROOT A{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n"
            "End Site{ OFFSET 1 0 0 }\n}\nMOTION\n\nFrames: 1\nFrame Time: 0.5\n1 2 3\n\n")
    bvh = read_bvh(write(tmp_path, text))
    assert bvh.skeleton.names == ["A", "A_End"] and bvh.rate == 2.0
    np.testing.assert_allclose(forward_kinematics(bvh.skeleton, bvh.motion)[0, 1], [2, 2, 3])


def _replace_line(number: int, line: str) -> str:
    lines = TINY.splitlines()
    lines[number - 1] = line
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("text", "line", "problem"),
    [
        (TINY.replace("HIERARCHY", "HIERARCH"), 1, "expected HIERARCHY"),
        (_replace_line(4, "  OFSET 1 2 3"), 4, "expected OFFSET"),
        (_replace_line(4, "  OFFSET 1 two 3"), 4, "expected an OFFSET value"),
        (_replace_line(9, "    CHANNELS 3 Xrotation Zrotation Wrotation"), 9, "unknown channel"),
        (_replace_line(9, "    CHANNELS x Xrotation"), 9, "expected the channel count"),
        (_replace_line(10, "    Begin Site"), 10, "expected JOINT, End Site or }"),
        (TINY.replace("Frames: 2", "Frames: 3"), 22, "'Frames: 3' but 2 rows follow"),
        (TINY.replace("Frames: 2", "Frames two"), 22, "expected 'Frames: <value>'"),
        (TINY.replace("Frames: 2", "Frames: two"), 22, "bad frame count 'two'"),
        (TINY.replace("Frame Time: .01", "Frame Time: 0"), 23, "bad frame time"),
        (TINY.replace("10 20 30 90", "10 20 30"), 25, "expected 11 values, found 10"),
        (TINY.replace("10 20 30 90", "10 20 abc 90"), 25, "bad value 'abc'"),
        (TINY.split("MOTION")[0], 21, "expected MOTION"),
        (TINY.split("  JOINT Slider")[0], 14, "expected } to close joint 'Root'"),
        (TINY.replace("JOINT Slider", "JOINT Arm"), None, "joint names repeat: Arm"),
    ],
)
def test_malformed_files_name_the_file_and_line(
    tmp_path: Path, text: str, line: int | None, problem: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(InputError) as err:
        read_bvh(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ")
    if line is not None:
        assert f": line {line}: " in message
    assert problem in message
    assert "\n" not in message


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_bvh(tmp_path / "none.bvh")


def test_binary_garbage_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.bvh"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(InputError, match="junk.bvh"):
        read_bvh(path)
