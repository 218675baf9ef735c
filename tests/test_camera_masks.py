"""Which cameras saw each point survives every offline step: gap filling, a template's
names and a take processed in chunks keep the C3D camera masks ``process`` writes."""

from __future__ import annotations

import warnings
from pathlib import Path

import c3d
import ezc3d
import numpy as np
import pytest

from openmocap.cli import main
from openmocap.output.c3d import read_c3d_points
from openmocap.output.trc import write_trc
from openmocap.synthetic.take import load_ground_truth, render_take
from openmocap.types import MarkerTable


def masks(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The ``c3d`` package's view: labels, (F, M) camera masks (bit k: camera k), (F, M)
    valid; and ezc3d reads the same points. (ezc3d decodes the residual word of a float
    C3D with its two bytes swapped, pyomeca/ezc3d#386: its masks cannot be compared.)"""
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No analog data found")
        reader = c3d.Reader(handle)
        labels = [label.strip() for label in reader.point_labels]
        points = np.array([p.copy() for _, p, _ in reader.read_frames()])  # (F, M, 5)
    valid = points[..., 3] >= 0
    data = ezc3d.c3d(str(path))
    xyz = np.asarray(data["data"]["points"])[:3].transpose(2, 1, 0)
    np.testing.assert_allclose(xyz[valid], points[..., :3][valid], atol=1e-3)
    return labels, points[..., 4].astype(np.int64), valid


def measured(path: Path) -> np.ndarray:
    """(F, M) the samples of a C3D that were measured (not filled, not missing)."""
    points = read_c3d_points(path)
    return ~np.isnan(points.table.xyz).any(axis=-1) & ~points.filled


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_take(tmp_path_factory.mktemp("masks") / "walk", n_cameras=4, n_frames=600,
                       seed=3)


def short_memory():  # -> Settings
    """A tracker that forgets in a fraction of a second: a 6 s take splits into chunks."""
    from openmocap.settings import Settings

    settings = Settings()
    settings.update({"tracks": {"forget_s": 0.1, "coast_s": 0.1, "rigid_window_s": 0.25}},
                    "test")
    return settings


@pytest.fixture(scope="module")
def plain(take: Path) -> Path:
    out = take.with_name("plain.c3d")
    assert main(["process", str(take), "-o", str(out), "--format", "c3d", "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def plain_short(take: Path) -> Path:
    from openmocap.processing import process_take

    out = take.with_name("short.c3d")
    process_take(take, out, settings=short_memory(), fmt="c3d")
    return out


def same_masks(path: Path, reference: Path) -> None:
    names, bits, _ = masks(path)
    ref_names, ref_bits, _ = masks(reference)
    ok = measured(path)
    assert ok.sum() > 1000
    assert (np.bitwise_count(bits[ok].astype(np.uint64)) >= 2).all()  # two cameras at least
    column = {n: j for j, n in enumerate(ref_names)}
    both = [(j, column[n]) for j, n in enumerate(names) if n in column]
    assert len(both) >= 20
    for j, k in both:
        rows = ok[:, j] & measured(reference)[:, k]
        np.testing.assert_array_equal(bits[rows, j], ref_bits[rows, k])


def test_the_plain_take_has_camera_masks(plain: Path) -> None:
    names, bits, valid = masks(plain)
    assert valid.mean() > 0.5
    assert (np.bitwise_count(bits[valid].astype(np.uint64)) >= 2).all()


def test_filled_gaps_keep_the_measured_samples_masks(take: Path, plain: Path) -> None:
    out = take.with_name("filled.c3d")
    assert main(["process", str(take), "-o", str(out), "--format", "c3d", "--fill-gaps", "10",
                 "--quiet"]) == 0
    assert read_c3d_points(out).filled.any()
    same_masks(out, plain)


def test_a_templates_names_keep_the_masks(take: Path, plain: Path, tmp_path: Path) -> None:
    truth = load_ground_truth(take)
    template = tmp_path / "first.trc"
    write_trc(template, MarkerTable(truth.names, truth.xyz[:1], truth.rate, "mm"))
    out = tmp_path / "named.c3d"
    assert main(["process", str(take), "-o", str(out), "--format", "c3d", "--no-labels",
                 "--template", str(template), "--quiet"]) == 0
    names, bits, _ = masks(out)
    ok = measured(out)
    assert ok.sum() > 1000
    assert (np.bitwise_count(bits[ok].astype(np.uint64)) >= 2).all()
    assert len(set(names) & set(truth.names)) >= 15  # named from the template


def test_a_take_processed_in_chunks_keeps_the_masks(take: Path, plain_short: Path,
                                                    tmp_path: Path) -> None:
    from distributed import Client, LocalCluster

    from openmocap.batch import OK, BatchOptions, Chunking, run_batch

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address="127.0.0.1:0", worker_dashboard_address="127.0.0.1:0"
                      ) as cluster, Client(cluster) as client:
        result = run_batch([take], BatchOptions(settings=short_memory(), fmt="c3d"),
                           out_dir=tmp_path, client=client, chunking=Chunking(chunks=2))
    report = result.reports[0]
    assert report.status == OK and report.chunks == 2, report.error
    same_masks(tmp_path / "walk.c3d", plain_short)
