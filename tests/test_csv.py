"""Tidy CSV output: one row per frame and marker, streaming, quoting, whole-take writes."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from openmocap.output.csv import HEADER, CSVWriter, write_csv
from openmocap.types import Markers3D, MarkerTable

NAMES = ["Head", "Left,Wrist", 'say "nan"', "Sacrum"]


def take(n_frames: int = 30, seed: int = 1):
    rng = np.random.default_rng(seed)
    m = len(NAMES)
    xyz = rng.uniform(-3000, 3000, (n_frames, m, 3))
    xyz[rng.random((n_frames, m)) < 0.2] = np.nan
    xyz[-1, -1] = np.nan
    residual = np.where(np.isnan(xyz[..., 0]), np.nan, rng.uniform(0.01, 2.0, (n_frames, m)))
    cameras = rng.random((n_frames, m, 5)) < 0.6
    return xyz, residual, cameras


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def check_rows(rows: list[dict[str, str]], xyz: np.ndarray, residual: np.ndarray,
               counts: np.ndarray, filled: np.ndarray, rate: float) -> None:
    n_frames, m = xyz.shape[:2]
    assert len(rows) == n_frames * m
    assert [r["marker"] for r in rows] == NAMES * n_frames
    assert [int(r["frame"]) for r in rows] == np.repeat(np.arange(n_frames), m).tolist()
    times = np.array([float(r["time"]) for r in rows]).reshape(n_frames, m)
    np.testing.assert_allclose(times, np.repeat(np.arange(n_frames)[:, None] / rate, m, 1),
                               atol=1e-6)
    got = np.array([[float(r[k]) if r[k] else np.nan for k in "xyz"] for r in rows])
    got = got.reshape(n_frames, m, 3)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(xyz))
    np.testing.assert_allclose(got, xyz, atol=6e-6)
    res = np.array([float(r["residual"]) if r["residual"] else np.nan for r in rows])
    np.testing.assert_allclose(res.reshape(n_frames, m), residual, atol=6e-5)
    missing = np.isnan(xyz).any(axis=-1)
    empty = np.array([[r[k] == "" for k in ("x", "y", "z", "residual")] for r in rows])
    np.testing.assert_array_equal(empty, np.repeat(missing.reshape(-1, 1), 4, axis=1))
    cams = np.array([int(r["cameras"]) for r in rows]).reshape(n_frames, m)
    np.testing.assert_array_equal(cams, np.where(missing, 0, counts))
    flags = np.array([int(r["filled"]) for r in rows]).reshape(n_frames, m)
    np.testing.assert_array_equal(flags, filled & ~missing)


def test_streamed_rows_read_back(tmp_path: Path) -> None:
    xyz, residual, cameras = take()
    filled = np.zeros(xyz.shape[:2], bool)
    filled[3, 0] = True
    path = tmp_path / "take.csv"
    writer = CSVWriter(path, NAMES, 250.0)
    for i in range(len(xyz)):
        writer.write(Markers3D(NAMES, xyz[i], residual[i], cameras[i]), filled=filled[i])
        assert not path.exists()
    partial = read_rows(writer.partial_path)  # valid CSV up to the last frame written
    assert len(partial) == len(xyz) * len(NAMES)
    writer.close()
    assert not writer.partial_path.exists()
    text = path.read_text()
    assert text.startswith(HEADER) and text.endswith("\n") and "\r" not in text
    check_rows(read_rows(path), xyz, residual, cameras.sum(axis=-1), filled, 250.0)


def test_whole_take_write_matches_the_stream(tmp_path: Path) -> None:
    xyz, residual, cameras = take(n_frames=12)
    streamed = tmp_path / "stream.csv"
    with CSVWriter(streamed, NAMES, 100.0) as writer:
        for i in range(len(xyz)):
            writer.write(Markers3D(NAMES, xyz[i], residual[i], cameras[i]))
    whole = tmp_path / "whole.csv"
    write_csv(whole, MarkerTable(NAMES, xyz, 100.0), residual=residual, cameras=cameras)
    assert whole.read_bytes() == streamed.read_bytes()
    filled = np.zeros(xyz.shape[:2], bool)
    filled[0] = True
    write_csv(whole, MarkerTable(NAMES, xyz, 100.0), residual=residual,
              cameras=cameras.sum(axis=-1), filled=filled)
    check_rows(read_rows(whole), xyz, residual,
               np.where(filled, 0, cameras.sum(axis=-1)), filled, 100.0)


def test_abort(tmp_path: Path) -> None:
    xyz, residual, cameras = take(n_frames=3)
    writer = CSVWriter(tmp_path / "a.csv", NAMES, 100.0)
    writer.write(Markers3D(NAMES, xyz[0], residual[0], cameras[0]))
    writer.abort(keep_partial=True)
    assert [p.name for p in tmp_path.iterdir()] == ["a.csv.partial"]
    writer = CSVWriter(tmp_path / "b.csv", NAMES, 100.0)
    writer.write(Markers3D(NAMES, xyz[0], residual[0], cameras[0]))
    writer.abort()
    assert [p.name for p in tmp_path.iterdir()] == ["a.csv.partial"]


def test_markers_found_during_the_take_have_rows_from_then_on(tmp_path: Path) -> None:
    xyz, residual, cameras = take(n_frames=6)
    path = tmp_path / "grow.csv"
    with CSVWriter(path, NAMES[:2], 100.0) as writer:
        for i in range(6):
            m = 2 if i < 3 else 4
            writer.write(Markers3D(NAMES[:m], xyz[i, :m], residual[i, :m], cameras[i, :m]))
    rows = read_rows(path)
    assert [r["marker"] for r in rows] == NAMES[:2] * 3 + NAMES * 3
    assert [int(r["frame"]) for r in rows] == [0, 0, 1, 1, 2, 2] + [3] * 4 + [4] * 4 + [5] * 4


def test_process_writes_a_tidy_csv(small_take: Path) -> None:
    from openmocap.cli import main

    output = small_take.with_name("walk.csv")
    assert main(["process", str(small_take), "--format", "csv", "-o", str(output),
                 "--quiet"]) == 0
    rows = read_rows(output)
    frames = [int(r["frame"]) for r in rows]
    assert frames == sorted(frames) and set(frames) == set(range(30))
    seen = [r for r in rows if r["x"]]
    assert len(seen) > 0.5 * len(rows)
    assert all(int(r["cameras"]) >= 2 and float(r["residual"]) >= 0 for r in seen)
    assert all(float(r["time"]) == pytest.approx(int(r["frame"]) / 100.0) for r in rows)
