"""Issue 18's Done-when for rigid bodies, through the real command line on rendered takes:
three similar 4-marker bodies flying through a 3 x 3 x 2 m volume, 6 cameras, 100 Hz, markers
2-4 px across, clutter on; found by ``openmocap bodies`` from the take alone, then
``process --bodies``, scored against the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.bodies.csv import HEADER, read_bodies_csv
from openmocap.bodies.model import read_bodies
from openmocap.bodies.score import score_bodies
from openmocap.cli import main
from openmocap.output.trc import read_trc
from openmocap.synthetic.bodies import render_body_take
from openmocap.synthetic.take import load_ground_truth

TAKES = {
    "issue": (3, 0, 1.0, 300, None),  # bodies, seed, speed, frames, marker diameter (mm)
    "fast": (3, 4, 2.0, 200, None),
}
ROTATION_DEG = {"issue": 0.3, "fast": 0.35}
"""The issue's limit on its take; twice as fast (4 times the angular acceleration), its
per-frame poses are noisier (0.55 deg, against 0.40): measured 0.28 deg smoothed."""


@pytest.fixture(scope="module", params=sorted(TAKES))
def processed(request, tmp_path_factory):
    n, seed, speed, frames, diameter = TAKES[request.param]
    root = tmp_path_factory.mktemp("bodies")
    take = root / "take"
    if diameter is None:
        assert main(["render", str(take), "--bodies", str(n), "--seed", str(seed), "--speed",
                     str(speed), "--frames", str(frames), "--quiet"]) == 0
    else:
        render_body_take(take, n, frames, 6, 100.0, seed, speed, marker_diameter=diameter)
    toml = root / "bodies.toml"
    assert main(["bodies", str(take), "-o", str(toml), "--quiet"]) == 0
    out = root / "out.trc"
    assert main(["process", str(take), "-o", str(out), "--bodies", str(toml), "--quiet"]) == 0
    return request.param, take, toml, out


def test_rendered_take_is_the_issues(processed):
    name, take, _, _ = processed
    gt = load_ground_truth(take)
    assert len(gt.cameras) == 6
    across = 2 * gt.radius[gt.drawn]
    if TAKES[name][4] is None:
        assert 2.0 <= np.percentile(across, 1) and np.percentile(across, 99) <= 4.0
    else:
        assert np.percentile(across, 50) > 3.0
    assert not (take / "labels.toml").exists()  # nothing but the images to go by


def test_bodies_found_posed_and_never_swapped(processed):
    name, take, toml, out = processed
    bodies = read_bodies(toml)
    markers = read_trc(out)
    score = score_bodies(take, bodies, out.with_name("out.bodies.csv"), markers.xyz)
    print(f"\n{name}: {score.summary()}")
    assert len(bodies) == 3 and None not in score.matched
    assert len(set(score.matched)) == 3
    assert max(score.gap_mm) < 0.5  # layouts from the take alone, within 0.5 mm
    assert score.swaps == 0
    # Posed wherever the reconstruction holds 3 or more of a body's markers...
    assert min(score.coverage_reconstructed) >= 0.99
    # ... which is most frames where the truth says 3 are in 2 cameras: the rest are
    # markers the reconstruction did not give (merged images, ambiguous 2-camera matches).
    assert min(score.coverage) >= 0.9
    assert score.position_mm <= 0.7 * score.marker_mm
    assert score.rotation_deg <= ROTATION_DEG[name]


def test_marker_file_names_the_bodies_markers(processed):
    _, take, toml, out = processed
    bodies = read_bodies(toml)
    table = read_trc(out)
    body_markers = [m for b in bodies for m in b.markers]
    assert table.names[: len(body_markers)] == body_markers
    rest = table.names[len(body_markers):]
    assert rest == [f"M{k + 1:03d}" for k in range(len(rest))]
    csv = read_bodies_csv(out.with_name("out.bodies.csv"))
    assert (out.with_name("out.bodies.csv").read_text().splitlines()[0]) == HEADER
    n_frames = len(table.xyz)
    assert len(csv["frame"]) == n_frames * len(bodies)
    # A body's markers in the marker file where its pose is: as many as it used.
    for k, body in enumerate(bodies):
        rows = csv["body"] == body.name
        tracked = csv["tracked"][rows] == 1
        cols = [table.names.index(m) for m in body.markers]
        seen = np.isfinite(table.xyz[:, cols]).all(axis=-1).sum(axis=1)
        assert (seen[tracked] == csv["markers"][rows][tracked]).all()
        assert np.isnan(csv["x"][rows][~tracked]).all()
        q = np.stack([csv[c][rows][tracked] for c in ("qx", "qy", "qz", "qw")], axis=1)
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
        del k


def test_bodies_toml_round_trip_and_seconds(processed, tmp_path):
    name, take, toml, _ = processed
    if name != "issue":
        pytest.skip("once is enough")
    short = tmp_path / "short.toml"
    assert main(["bodies", str(take), "-o", str(short), "--seconds", "2", "--quiet"]) == 0
    a, b = read_bodies(toml), read_bodies(short)
    assert [x.name for x in a] == [x.name for x in b]
    assert Path(take.with_name(take.name + ".bodies.toml")).exists() is False
