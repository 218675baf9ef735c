"""Naming markers from a template: loading templates, matching distance structure, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.labels.template import (
    Template,
    label_table,
    load_template,
    match_template,
)
from openmocap.motion.sources import load_motion, trim_missing
from openmocap.output.trc import write_trc
from openmocap.types import MarkerTable


@pytest.fixture(scope="module")
def walk(fixtures: Path):
    """walking2.c3d's busy frames at 100 Hz: 44 markers, mm, Z up."""
    from openmocap.motion.sources import resample

    return resample(trim_missing(load_motion(fixtures / "opensim" / "walking2.c3d"), 0.9),
                    100.0)


def frame_template(motion, frame: int) -> Template:
    ok = np.isfinite(motion.xyz[frame]).all(axis=1)
    return Template([n for n, k in zip(motion.names, ok, strict=True) if k],
                    motion.xyz[frame][ok])


def right(names_of_rows: list[str | None], truth: list[str]) -> float:
    return float(np.mean([a == b for a, b in zip(names_of_rows, truth, strict=True)]))


def test_load_template_from_trc_c3d_and_bvh(fixtures: Path, tmp_path: Path, walk) -> None:
    static = load_template(fixtures / "opensim" / "subject01_static.trc")
    assert len(static.names) == 49 and static.xyz.shape == (49, 3)
    assert np.ptp(static.xyz[:, 2]) > 1000  # Z up, mm: a standing person
    c3d = load_template(fixtures / "opensim" / "walking2.c3d")
    assert len(c3d.names) == 44  # the fullest frame
    bvh = load_template(fixtures / "cmu" / "131_01.bvh")
    assert "Head" in bvh.names and "LeftToe_End" in bvh.names
    assert np.ptp(bvh.xyz[:, 2]) > 1000
    one = tmp_path / "one.trc"
    write_trc(one, MarkerTable(walk.names, walk.xyz[5:6], 100.0, "mm"))
    t = load_template(one)
    np.testing.assert_allclose(t.xyz, walk.xyz[5], atol=1e-4)


def test_bad_template_files(fixtures: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="template file not found"):
        load_template(tmp_path / "none.trc")
    with pytest.raises(InputError, match="unknown template format"):
        load_template(tmp_path / "x.txt")
    with pytest.raises(InputError, match="frame 5000 is out of range"):
        load_template(fixtures / "opensim" / "walking2.c3d", frame=5000)


def test_one_frame_is_matched_to_a_nearby_pose(walk) -> None:
    # A single frame has no rigidity to go by: every distance must agree, so only a pose
    # near the template's is reliable (a whole take is the real use, below).
    template = frame_template(walk, 40)
    for frame in (35, 45):
        found = match_template(template, walk.xyz[frame])
        names = [template.names[k] if k >= 0 else None for k in found.name]
        assert right(names, walk.names) >= 0.95


def test_a_mirror_image_shows_in_the_handedness(walk) -> None:
    # A body and its mirror image have the same distances: only handedness tells them apart.
    template = frame_template(walk, 0)
    found = match_template(template, walk.xyz[90])
    assert found.handedness > 0
    mirrored = match_template(template, walk.xyz[90] * np.array([-1.0, 1.0, 1.0]))
    assert mirrored.handedness < 0


def fragments(motion, seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """The take's tracks as a tracker might give them: some markers' tracks broken by an
    occlusion into two columns, in shuffled column order."""
    rng = np.random.default_rng(seed)
    columns, truth = [], []
    for m, name in enumerate(motion.names):
        track = motion.xyz[:, m]
        if rng.random() < 0.3:
            cut = rng.integers(30, len(track) - 30)
            first, second = track.copy(), track.copy()
            first[cut:] = np.nan
            second[: cut + 20] = np.nan
            columns += [first, second]
            truth += [name, name]
        else:
            columns.append(track)
            truth.append(name)
    order = rng.permutation(len(columns))
    return np.stack(columns, axis=1)[:, order], [truth[i] for i in order]


@pytest.mark.parametrize("template_frame", [0, 120])
def test_a_whole_take_of_tracks_is_named(walk, template_frame: int) -> None:
    xyz, truth = fragments(walk)
    found = label_table(xyz, frame_template(walk, template_frame))
    assert found.placed == 44
    samples = np.isfinite(xyz).all(axis=2).sum(axis=0)
    good = np.array([a == b for a, b in zip(found.names, truth, strict=True)])
    assert (samples * good).sum() / samples.sum() >= 0.95  # of the marker-frames


def test_a_template_of_another_trial_of_the_same_marker_set(fixtures: Path, walk) -> None:
    other = load_template(fixtures / "opensim" / "test_walking.c3d", frame=500)
    assert len(other.names) == 40  # its 40 markers, all of walking2's but the head
    xyz, truth = fragments(walk, seed=1)
    found = label_table(xyz, other)
    samples = np.isfinite(xyz).all(axis=2).sum(axis=0)
    known = np.array([t in other.names for t in truth])
    good = np.array([a == b for a, b in zip(found.names, truth, strict=True)])
    assert (samples * good)[known].sum() / samples[known].sum() >= 0.95
    assert all(n is None for n, k in zip(found.names, known, strict=True) if not k)


def test_a_template_of_another_marker_set_names_almost_nothing(fixtures: Path, walk) -> None:
    static = load_template(fixtures / "opensim" / "subject01_static.trc")
    found = label_table(fragments(walk)[0], static)
    assert found.placed < len(static.names) // 4
