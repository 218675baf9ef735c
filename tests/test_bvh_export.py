"""BVH export: a rendered CMU walk, reconstructed, fitted to its skeleton and read back."""

from __future__ import annotations

from pathlib import Path

import bvh as bvh_package
import numpy as np
import pytest
import tomli_w

from openmocap.cli import main
from openmocap.errors import InputError
from openmocap.labels.bvh import read_bvh
from openmocap.labels.labels_file import read_labels
from openmocap.motion.bvh_markers import CMU_SCALE, motion_from_bvh
from openmocap.motion.sources import z_up
from openmocap.output.bvh import BVHWriter, from_z_up
from openmocap.output.trc import read_trc
from openmocap.skeleton import forward_kinematics
from openmocap.skeleton_ik import solve_ik
from openmocap.synthetic.take import load_ground_truth

FRAMES = 150


@pytest.fixture(scope="module")
def walk(fixtures: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """131_01 rendered by 6 cameras, processed to TRC (what was reconstructed) and to BVH."""
    folder = tmp_path_factory.mktemp("bvh")
    skeleton = fixtures / "cmu" / "131_01.bvh"
    take = folder / "131_01"
    assert main(["render", str(take), "--motion", str(skeleton), "--cameras", "6",
                 "--frames", str(FRAMES), "--quiet"]) == 0
    assert main(["process", str(take), "--quiet"]) == 0
    assert main(["process", str(take), "--format", "bvh", "--skeleton", str(skeleton),
                 "--quiet"]) == 0
    return {"take": take, "skeleton": skeleton, "trc": folder / "131_01.trc",
            "bvh": folder / "131_01.bvh"}


def test_joints_within_10_mm_of_the_original(walk: dict[str, Path]) -> None:
    truth = load_ground_truth(walk["take"])
    ours = read_bvh(walk["bvh"])
    markers = read_trc(walk["trc"])
    assert ours.n_frames == FRAMES and ours.rate == 100.0
    # Our file is in mm, Y up (BVH's convention); the take's world is Z up.
    joints = z_up(forward_kinematics(ours.skeleton, ours.motion), "y")
    errors = []
    joint_markers = [n for n in markers.names if n in truth.names]  # not M001... (unlabelled)
    for name in joint_markers:
        seen = np.isfinite(markers.xyz[:, markers.names.index(name)]).all(axis=-1)
        error = np.linalg.norm(joints[:, ours.skeleton.index(name)]
                               - truth.xyz[:, truth.names.index(name)], axis=-1)
        errors.append(error[seen])
    errors = np.concatenate(errors)
    print(f"{len(joint_markers)} joints, {len(errors)} samples: median {np.median(errors):.2f} "
          f"mm, 99th percentile {np.percentile(errors, 99):.2f} mm, max {errors.max():.2f} mm")
    assert len(joint_markers) >= 20 and len(errors) >= 0.9 * 20 * FRAMES
    assert np.median(errors) < 1.0
    assert errors.max() <= 10.0


def test_the_bvh_package_reads_it(walk: dict[str, Path]) -> None:
    ours = read_bvh(walk["bvh"])
    parsed = bvh_package.Bvh(walk["bvh"].read_text())
    joints = [j for j in ours.skeleton.joints if not j.is_end_site]
    assert parsed.get_joints_names() == [j.name for j in joints]
    assert parsed.nframes == FRAMES and parsed.frame_time == pytest.approx(0.01)
    for joint in joints:
        assert parsed.joint_channels(joint.name) == joint.channels
        np.testing.assert_allclose(parsed.joint_offset(joint.name), joint.offset, atol=1e-5)
    values = np.array(parsed.frames, dtype=np.float64)
    np.testing.assert_array_equal(values, ours.motion)


def blender_layout_problems(text: str) -> list[str]:
    """What Blender's BVH importer (io_anim_bvh) would trip on: it reads the file line by line
    (a joint line, then ``{``, ``OFFSET x y z``, ``CHANNELS n ...``; ``Frames: n`` and
    ``Frame Time: t`` as whole lines) and reads three rotations for any rotating joint."""
    lines = [line.split() for line in text.splitlines() if line.split()]
    problems, channels = [], 0
    if lines[0] != ["HIERARCHY"]:
        problems.append("line 1 is not HIERARCHY")
    i = 1
    while i < len(lines) and lines[i] != ["MOTION"]:
        words = lines[i]
        if words[0] in ("ROOT", "JOINT"):
            block, offset, chans = lines[i + 1], lines[i + 2], lines[i + 3]
            rotations = [c for c in chans[2:] if c.endswith("rotation")]
            if (block != ["{"] or offset[0] != "OFFSET" or len(offset) != 4 or len(words) != 2
                    or chans[0] != "CHANNELS" or int(chans[1]) != len(chans) - 2
                    or len(rotations) not in (0, 3)):
                problems.append(f"joint {words[1:]} is not laid out as Blender reads it")
            channels += int(chans[1])
            i += 4
        elif words[:2] == ["End", "Site"]:
            if lines[i + 1] != ["{"] or lines[i + 2][0] != "OFFSET" or lines[i + 3] != ["}"]:
                problems.append("an End Site is not laid out as Blender reads it")
            i += 4
        elif words == ["}"]:
            i += 1
        else:
            problems.append(f"unexpected line {' '.join(words)!r}")
            i += 1
    head = lines[i + 1:i + 3]
    if len(head) < 2 or len(head[0]) != 2 or head[0][0] != "Frames:" or len(head[1]) != 3 \
            or head[1][:2] != ["Frame", "Time:"]:
        problems.append("MOTION is not followed by 'Frames: n' and 'Frame Time: t'")
        return problems
    rows = lines[i + 3:]
    if len(rows) != int(head[0][1]) or any(len(row) != channels for row in rows):
        problems.append("the motion rows do not match the frame count and channels")
    return problems


def test_blender_importer_layout(walk: dict[str, Path]) -> None:
    assert blender_layout_problems(walk["bvh"].read_text()) == []


def test_ik_reproduces_an_exact_skeleton_motion(fixtures: Path) -> None:
    """No rendering: the CMU joints themselves, fitted back to within 0.1 mm."""
    source = read_bvh(fixtures / "cmu" / "131_01.bvh")
    markers = motion_from_bvh(source)  # mm, Z up, zero-offset joints merged
    frames = 100
    truth = forward_kinematics(source.skeleton, source.motion[:frames]) * CMU_SCALE
    for lengths in ("data", "skeleton"):
        fit = solve_ik(source.skeleton, markers.names, from_z_up(markers.xyz[:frames], "y"),
                       lengths=lengths)
        error = np.linalg.norm(forward_kinematics(fit.skeleton, fit.motion) - truth, axis=-1)
        assert error.max() < 0.1, lengths
        assert np.nanmax(fit.rms) < 0.1


def test_missing_skeleton_or_too_few_joints(walk: dict[str, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    take = walk["take"]
    output = tmp_path / "out.bvh"
    assert main(["process", str(take), "--format", "bvh", "-o", str(output), "--quiet"]) == 2
    message = capsys.readouterr().err.strip()
    assert "\n" not in message and "--skeleton" in message
    labels = read_labels(take / "labels.toml")
    few = {camera: {n: list(xy) for n, xy in points.items() if n in ("Hips", "Head")}
           for camera, points in labels.items()}
    (tmp_path / "few.toml").write_text(tomli_w.dumps(few))
    assert main(["process", str(take), "--format", "bvh", "-o", str(output), "--skeleton",
                 str(walk["skeleton"]), "--labels", str(tmp_path / "few.toml"), "--quiet"]) == 2
    message = capsys.readouterr().err.strip()
    assert "\n" not in message and "at least 3" in message
    assert list(tmp_path.iterdir()) == [tmp_path / "few.toml"]
    skeleton = read_bvh(walk["skeleton"]).skeleton
    with pytest.raises(InputError, match="at least 3"):
        BVHWriter(output, ["Hips", "Head", "Nose"], 100.0, skeleton=skeleton)
    with pytest.raises(InputError, match="one bone apart"):
        BVHWriter(output, ["Hips", "LeftKnee", "Head"], 100.0, skeleton=skeleton)
    assert list(tmp_path.iterdir()) == [tmp_path / "few.toml"]
