"""Finding bodies in a marker table, ``openmocap bodies`` on marker files, bodies.toml
errors through the real command line, and the OUT.bodies.csv format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.bodies.csv import HEADER, bodies_csv, bodies_csv_path, read_bodies_csv
from openmocap.bodies.find import find_bodies, signature_gap, too_alike
from openmocap.bodies.model import RigidBody, read_bodies
from openmocap.cli import main
from openmocap.output.trc import write_trc
from openmocap.synthetic.bodies import body_flight
from openmocap.types import MarkerTable


def _table(seed: int, noise: float, n_frames: int = 600):
    """A flight's markers as a tracker gives them: noisy, every marker's track broken in
    two fragments (other columns) at a random frame, shuffled columns, plus people-like
    markers (moving, not rigid) and a static reflection."""
    flight = body_flight(3, n_frames, seed=seed)
    rng = np.random.default_rng(seed)
    xyz = flight.motion.xyz + rng.normal(0.0, noise, flight.motion.xyz.shape)
    cols = []
    for m in range(xyz.shape[1]):
        cut = rng.integers(n_frames // 4, 3 * n_frames // 4)
        a, b = xyz[:, m].copy(), xyz[:, m].copy()
        a[cut:] = np.nan
        b[:cut + rng.integers(1, 20)] = np.nan  # a gap between the fragments
        cols += [a, b]
    t = np.arange(n_frames)[:, None] / 100.0
    for k in range(6):  # markers on something that bends: distances change by centimetres
        phase = rng.uniform(0, 6, 3)
        cols.append(np.concatenate([400 * np.sin(t * (1 + k / 3) + phase[:1]),
                                    300 * np.cos(t * 0.7 + phase[1:2]) + 60 * k,
                                    1000 + 200 * np.sin(2 * t + phase[2:])], axis=1))
    cols.append(np.tile([1400.0, 1400.0, 10.0], (n_frames, 1)))  # a static reflection
    table = np.stack(cols, axis=1)
    order = rng.permutation(table.shape[1])
    return flight, table[:, order]


@pytest.mark.parametrize("seed,noise", [(0, 0.5), (5, 1.0), (9, 0.2)])
def test_every_body_found_with_its_layout(seed, noise):
    flight, table = _table(seed, noise)
    found = find_bodies(table, 100.0)
    assert [b.name for b in found.bodies] == ["body1", "body2", "body3"]
    assert [b.id for b in found.bodies] == [1, 2, 3]
    assert found.noise_mm < 2 * noise + 0.2
    truths = [b.layout for b in flight.bodies]
    matched = set()
    for body in found.bodies:
        assert len(body.layout) == 4 and all(len(m) == 2 for m in found.columns[
            found.bodies.index(body)])  # both fragments of every marker merged
        np.testing.assert_allclose(body.layout.mean(axis=0), 0.0, atol=1e-9)
        np.testing.assert_allclose(body.pivot, 0.0)
        gaps = [signature_gap(body.layout, t)[0] for t in truths]
        best = int(np.argmin(gaps))
        assert gaps[best] < 0.5
        matched.add(best)
    assert matched == {0, 1, 2}
    assert found.warnings == []


def test_bodies_too_alike_are_warned_with_their_distances():
    layout = np.array([[0.0, 0.0, 0.0], [110.0, 0.0, 0.0], [30.0, 80.0, 0.0], [50, 20, 45]])
    twin = layout.copy()
    twin[3] += [3.0, 0.0, 0.0]
    far = layout.copy()
    far[3] += [25.0, 0.0, 0.0]
    bodies = [RigidBody("a", 1, layout), RigidBody("b", 2, twin), RigidBody("c", 3, far)]
    warnings = too_alike(bodies, 4.0)
    assert len(warnings) == 1
    assert "a and b" in warnings[0] and "110.0/110.0" in warnings[0]


def test_nothing_rigid_finds_nothing():
    rng = np.random.default_rng(1)
    walk = np.cumsum(rng.normal(0, 5.0, (400, 8, 3)), axis=0)
    found = find_bodies(walk, 100.0)
    assert found.bodies == []


def _write_trc(path: Path, xyz: np.ndarray) -> Path:
    names = [f"M{k + 1:03d}" for k in range(xyz.shape[1])]
    write_trc(path, MarkerTable(names, xyz, 100.0, "mm"))
    return path


def test_bodies_command_on_a_marker_file(tmp_path, capsys):
    flight, table = _table(2, 0.5, 400)
    trc = _write_trc(tmp_path / "flight.trc", table)
    out = tmp_path / "bodies.toml"
    assert main(["bodies", str(trc), "-o", str(out), "--seconds", "3", "--quiet"]) == 0
    bodies = read_bodies(out)
    assert len(bodies) == 3 and all(len(b.layout) == 4 for b in bodies)
    # No rigid cluster: exit 3, a warning, no file.
    rng = np.random.default_rng(0)
    walk = _write_trc(tmp_path / "walk.trc", np.cumsum(rng.normal(0, 5, (300, 6, 3)), axis=0))
    none = tmp_path / "none.toml"
    assert main(["bodies", str(walk), "-o", str(none)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no rigid cluster" in err[0]
    assert not none.exists()
    assert main(["bodies", str(trc), "-o", str(none), "--seconds", "-1"]) == 2
    assert main(["bodies", str(tmp_path / "missing.trc"), "-o", str(none)]) == 2
    assert not none.exists()


BAD = {
    "two markers": ('[bodies.wand]\nid = 1\nlayout = [[0, 0, 0], [100, 0, 0]]\n', "wand"),
    "duplicate id": ('[bodies.a]\nid = 1\nlayout = [[0,0,0],[100,0,0],[0,80,0]]\n'
                     '[bodies.b]\nid = 1\nlayout = [[0,0,0],[90,0,0],[0,70,0]]\n', "body b"),
    "duplicate name": ('[bodies.a]\nid = 1\nlayout = [[0,0,0],[100,0,0],[0,80,0]]\n'
                       '[bodies.a]\nid = 2\nlayout = [[0,0,0],[90,0,0],[0,70,0]]\n', "'a'"),
    "duplicate marker": ('[bodies.a]\nid = 1\nlayout = [[0,0,0],[100,0,0],[0,80,0]]\n'
                         'markers = ["p", "q", "r"]\n'
                         '[bodies.b]\nid = 2\nlayout = [[0,0,0],[90,0,0],[0,70,0]]\n'
                         'markers = ["s", "q", "t"]\n', "body b"),
    "nan": ('[bodies.drone]\nid = 1\nlayout = [[0,0,0],[100,nan,0],[0,80,0]]\n', "drone"),
    "inf pivot": ('[bodies.drone]\nid = 1\nlayout = [[0,0,0],[100,0,0],[0,80,0]]\n'
                  'pivot = [0, inf, 0]\n', "drone"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_bodies_file_is_one_line_exit_2(case, small_take, tmp_path, capsys):
    text, named = BAD[case]
    bad = tmp_path / "bodies.toml"
    bad.write_text(text)
    out = tmp_path / "out.trc"
    status = main(["process", str(small_take), "-o", str(out), "--bodies", str(bad),
                   "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1 and str(bad) in err[0] and named in err[0], err
    assert not out.exists() and not bodies_csv_path(out).exists()


def test_bodies_csv_format(tmp_path):
    position = np.array([[[1.0, 2.0, 3.0], [np.nan] * 3]])
    quaternion = np.array([[[0.0, 0.0, 0.0, 1.0], [np.nan] * 4]])
    text = bodies_csv(["a", "b"], 100.0, position, quaternion, np.array([[0.25, np.nan]]),
                      np.array([[4, 0]]), np.array([[True, False]]))
    lines = text.splitlines()
    assert lines[0] == HEADER == "frame,time,body,x,y,z,qx,qy,qz,qw,residual_mm,markers,tracked"
    assert lines[1].split(",") == ["0", "0.000000", "a", "1.0000", "2.0000", "3.0000",
                                   "0.0000000", "0.0000000", "0.0000000", "1.0000000",
                                   "0.2500", "4", "1"]
    assert lines[2] == "0,0.000000,b,,,,,,,,,0,0"
    path = tmp_path / "t.bodies.csv"
    path.write_text(text)
    back = read_bodies_csv(path)
    assert back["body"].tolist() == ["a", "b"] and np.isnan(back["x"][1])
    assert bodies_csv_path(tmp_path / "take.trc") == tmp_path / "take.bodies.csv"
