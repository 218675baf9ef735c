"""Names that stick: the naming pass on tracker tables made from real motion.

A tracker loses a marker at each occlusion and starts a new column when it comes back;
these tests cut true trajectories (the CMU walk, an OpenSim gait trial) the same way, add
a reflection, blips and a swap, and check that the names come back on every fragment and
never on the wrong one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.labels.fit import Expectation, swapped_frames
from openmocap.labels.live_naming import OnlineNamer
from openmocap.labels.model import MarkerModel
from openmocap.labels.naming import fragments, name_table
from openmocap.motion.sources import default_motion, resample
from openmocap.output.trc import read_trc

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def _motion(which: str) -> tuple[list[str], np.ndarray]:
    if which == "cmu walk":
        walk = default_motion()
        return walk.names, walk.xyz
    table = resample(read_trc(FIXTURES / "opensim" / "walking2_excerpt.trc"), 100.0)
    return table.names, table.xyz


def _tracked(xyz: np.ndarray, seed: int = 0) -> tuple[np.ndarray, list[int], np.ndarray]:
    """A tracker's columns for true positions ``xyz`` (F, M, 3): noise, three occlusions a
    marker, each reappearance in a new column; a static reflection and a few blips.
    Returns (table (F, n, 3), the true marker of each column (-1: none), columns' starts)."""
    rng = np.random.default_rng(seed)
    F, M, _ = xyz.shape
    seen = np.isfinite(xyz).all(axis=2)
    for m in range(M):
        for _ in range(3):
            start = int(rng.integers(10, F - 40))
            seen[start:start + int(rng.integers(3, 25)), m] = False
    columns, truth = [], []
    for m in range(M):
        cut = np.flatnonzero(np.diff(np.concatenate([[0], seen[:, m].astype(np.int8), [0]])))
        for k, (s, e) in enumerate(zip(cut[::2], cut[1::2], strict=True)):
            col = np.full((F, 3), np.nan)
            col[s:e] = xyz[s:e, m] + rng.normal(scale=0.2, size=(e - s, 3))
            if k == 0:
                columns.insert(m, col)  # each marker's first run: the labelled column m
                truth.insert(m, m)
            else:
                columns.append(col)
                truth.append(m)
    reflection = np.full((F, 3), np.nan)
    reflection[:] = np.nanmean(xyz[:, 0], axis=0) + [900.0, 0.0, 0.0]
    columns.append(reflection)
    truth.append(-1)
    for _ in range(4):  # ghosts of a moment
        blip = np.full((F, 3), np.nan)
        at = int(rng.integers(0, F - 5))
        blip[at:at + 3] = np.nanmean(xyz[at], axis=0) + rng.normal(scale=300.0, size=3)
        columns.append(blip)
        truth.append(-1)
    return np.stack(columns, axis=1), truth, np.zeros(0)


def _score(result, names, truth, table, true_names):
    """(named fraction of the markers' samples, wrong fraction of the named samples)."""
    got = wrong = total = 0
    for j, m in enumerate(truth):
        if m < 0:
            continue
        mine = np.isfinite(table[:, j]).all(axis=1)
        total += mine.sum()
        if true_names[m] not in result.names:
            continue
        k = result.names.index(true_names[m])
        got += (mine & (result.source[:, k] == j)).sum()
    for k, name in enumerate(result.names[:result.n_model]):
        src = result.source[:, k]
        has = src >= 0
        wrong += sum(truth[j] < 0 or true_names[truth[j]] != name for j in src[has])
    return got / total, wrong / max(got, 1)


def _subject_model() -> MarkerModel:
    """The OpenSim subject's model, learned from their other trial."""
    other = read_trc(FIXTURES / "opensim" / "test_walking_excerpt.trc")
    model = MarkerModel([])
    model.learn(other.names, other.xyz)
    return model


@pytest.mark.parametrize("which", ["cmu walk", "opensim gait"])
def test_every_fragment_of_a_labelled_marker_gets_its_name_back(which: str) -> None:
    """Three occlusions a marker in a few seconds, each a new track: most come back named,
    none under another name. The CMU walk from its frame-0 labels alone; the gait trial
    (soft tissue, and joint centres 5 cm from their condyles, which keep nearly the
    condyles' distances to the shank) with the subject's model from another trial."""
    names, xyz = _motion(which)
    table, truth, _ = _tracked(xyz)
    seeds = {m: names[m] for m in range(len(names))}
    model = None if which == "cmu walk" else _subject_model()
    result = name_table(table, seeds, model, rate=100.0)
    named, wrong = _score(result, names, truth, table, names)
    assert wrong == 0, f"{wrong:.4f}"
    assert named >= 0.9, f"{named:.3f}"
    # One column per marker: the model's (in its order), then the labels' it lacks.
    order = [] if model is None else list(model.names)
    assert result.names[:result.n_model] == order + [n for n in names if n not in order]
    assert result.dropped["static"] == 1 and result.dropped["blip"] >= 3


@pytest.mark.parametrize("which", ["cmu walk", "opensim gait"])
def test_a_marker_no_label_names_is_never_given_another_name(which: str) -> None:
    names, xyz = _motion(which)
    table, truth, _ = _tracked(xyz, seed=1)
    left_out = {names.index(n) for n in names[::5]}  # a fifth of the markers unlabelled
    seeds = {m: names[m] for m in range(len(names)) if m not in left_out}
    result = name_table(table, seeds, rate=100.0)
    named, wrong = _score(result, names, truth, table, names)
    assert wrong <= 0.005, f"{wrong:.4f}"
    unnamed = [j for j, m in enumerate(truth) if m in left_out]
    for k in range(result.n_model):
        assert not np.isin(result.source[:, k], unnamed).any()
    # They are kept, as M### columns of their own.
    assert len(result.names) > result.n_model


def test_a_swap_the_tracker_made_is_put_right() -> None:
    names, xyz = _motion("cmu walk")
    F = len(xyz)
    a, b = names.index("LeftToe"), names.index("LeftToe_End")
    table = xyz.copy()
    table[100:160, [a, b]] = table[100:160, [b, a]]  # exchanged, no gap, no jump
    seeds = {m: names[m] for m in range(len(names))}
    result = name_table(table, seeds, rate=100.0)
    for m in (a, b):
        k = result.names.index(names[m])
        np.testing.assert_allclose(result.xyz[:, k], xyz[:, m], equal_nan=True)
    model = MarkerModel([])
    model.learn(names, xyz)
    assert swapped_frames(table, a, b, Expectation.of(model)).sum() == 60
    assert not swapped_frames(xyz, a, b, Expectation.of(model)).any()
    assert F > 160


def test_a_model_names_a_take_that_has_no_labels() -> None:
    """A model learned from one gait trial names another's tracks (here: seeded by its
    reference pose, the names of the longest tracks), none wrongly."""
    from openmocap.processing import _seeds_from_model

    train = read_trc(FIXTURES / "opensim" / "walking2_excerpt.trc")
    model = MarkerModel([])
    model.learn(train.names, train.xyz)
    other = resample(read_trc(FIXTURES / "opensim" / "test_walking_excerpt.trc"), 100.0)
    table, truth, _ = _tracked(other.xyz, seed=2)
    warnings: list[str] = []
    seeds = _seeds_from_model(model, table, warnings)
    result = name_table(table, seeds, model, rate=100.0)
    named, wrong = _score(result, other.names, truth, table, other.names)
    assert wrong <= 0.005 and named >= 0.9, f"{named:.3f} named, {wrong:.4f} wrong"
    assert set(result.missing) == set(model.names) - set(other.names)  # the head markers


def test_fragments_cut_a_column_at_gaps_and_jumps() -> None:
    x = np.zeros((20, 1, 3))
    x[:, 0, 0] = np.arange(20.0)
    x[8] = np.nan
    x[14:, 0, 1] = 200.0  # another marker from frame 14
    cuts = [(f.start, f.stop) for f in fragments(x)]
    assert cuts == [(0, 8), (9, 14), (14, 20)]


def test_live_naming_gives_a_returning_marker_its_label() -> None:
    names, xyz = _motion("cmu walk")
    namer = OnlineNamer(names)
    lost = names.index("LeftKnee")
    given: dict[int, str] = {}
    for f in range(len(xyz)):
        columns = list(names) + ["M001"]
        frame = np.vstack([xyz[f], np.full((1, 3), np.nan)])
        if f >= 150:  # the knee comes back from an occlusion as a new column
            frame[-1], frame[lost] = frame[lost], np.nan
        out, _ = namer.step(columns, frame)
        given.update(out)
        if given:
            break
    assert given == {len(names): "LeftKnee"}
    assert f < 150 + 20  # within 0.2 s


@pytest.mark.parametrize("which", ["cmu walk", "opensim walking"])
def test_live_naming_names_them_all_again_after_every_track_was_lost(which: str) -> None:
    # Every marker lost at once (a live pipeline that skipped a second of frames): they all
    # come back as new unnamed columns, with no named marker left to name them by. The
    # marker set's distances alone name them again, and none wrongly.
    names, xyz = _motion(which)
    K, back = len(names), 600
    xyz = np.concatenate([xyz, xyz[::-1]] * (1 + (back + 100) // (2 * len(xyz))))  # a bounce
    namer = OnlineNamer(names)
    columns = list(names) + [f"M{k + 1:03d}" for k in range(K)]
    column_of = np.arange(K)  # where each marker is written
    given: dict[int, str] = {}
    for f in range(back + 100):
        if f == back - 150:  # 1.5 s unseen, then each marker back in a new column
            column_of = np.arange(K, 2 * K)
        frame = np.full((2 * K, 3), np.nan)
        if not back - 150 <= f < back:
            frame[column_of] = xyz[f]
        out, _ = namer.step(columns, frame)
        for column, name in out.items():
            assert column >= K and column - K not in given
            given[column - K] = name
            column_of[column - K] = names.index(name)  # the tracker takes the label's column
    seen = int(np.isfinite(xyz[back:back + 100]).all(axis=2).any(axis=0).sum())
    wrong = {names[m]: n for m, n in given.items() if n != names[m]}
    assert not wrong
    assert len(given) >= 0.9 * seen


@pytest.mark.parametrize("which", ["cmu walk", "opensim walking"])
def test_live_naming_takes_a_name_off_a_track_that_took_another_marker(which: str) -> None:
    # A labelled track that jumps to another marker (a merged blob that parted the wrong way)
    # keeps misfitting its rigid partners: within 0.2 s its name is doubted, to be taken off.
    # On the clean walk no name ever is.
    names, xyz = _motion(which)
    jump = 300
    xyz = np.concatenate([xyz, xyz[::-1]] * (1 + (jump + 100) // (2 * len(xyz))))
    seen = np.isfinite(xyz[jump:jump + 100]).all(axis=2).all(axis=0)
    expect = Expectation.of_table(xyz[:jump:5])
    rigid = expect.confirmed.sum(axis=1)
    a = int(np.argmax(np.where(seen, rigid, -1)))  # a marker with rigid partners, in view
    far = np.linalg.norm(xyz[jump] - xyz[jump, a], axis=1)
    b = int(np.argmax(np.where(seen, far, -1)))  # the marker its track takes, far off
    for clean in (True, False):
        namer = OnlineNamer(names)
        doubted = []
        for f in range(jump + 100):
            frame = xyz[f].copy()
            if not clean and f >= jump:
                frame[a] = xyz[f, b]
            namer.step(list(names), frame)
            doubted += [(f, c) for c in namer.doubted]
        if clean:
            assert doubted == []
        else:
            assert doubted and doubted[0][1] == a and doubted[0][0] < jump + 20
