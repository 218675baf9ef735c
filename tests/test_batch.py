"""``openmocap batch``: takes on a real Dask cluster, outputs equal to ``process``'s, faults."""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from openmocap.batch import (
    FAILED,
    OK,
    SKIPPED,
    BatchOptions,
    Chunking,
    run_batch,
    summary_table,
)
from openmocap.cli import main
from openmocap.reconstruction.stitch import Chunk, chunk_ranges, stitch

GOOD = ["a", "b", "c", "d", "e"]


@pytest.fixture(scope="module")
def takes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five small rendered takes (3 cameras, 30 frames, different rigs and noise) and a
    copy of one with a corrupt frame; ``ref/`` holds what ``openmocap process`` writes."""
    from openmocap.synthetic.take import render_take

    root = tmp_path_factory.mktemp("batch")
    for seed, name in enumerate(GOOD):
        render_take(root / name, n_cameras=3, n_frames=30, seed=seed)
    shutil.copytree(root / "a", root / "bad")
    (root / "bad" / "cam1" / "frame_000007.png").write_bytes(b"not a png")
    (root / "ref").mkdir()
    for name in GOOD:
        assert main(["process", str(root / name), "-o", str(root / "ref" / f"{name}.trc"),
                     "--quiet"]) == 0
    return root


@pytest.fixture(scope="module")
def local_client():
    """An in-process cluster (threads) for the tests that are not about processes."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address="127.0.0.1:0", worker_dashboard_address="127.0.0.1:0"
                      ) as cluster, Client(cluster) as client:
        yield client


def _inputs(root: Path) -> list[str]:
    return [str(root / n) for n in [*GOOD[:3], "bad", *GOOD[3:]]]


def test_batch_on_worker_processes_matches_process(takes: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    status = main(["batch", *_inputs(takes), "--workers", "2", "-o", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert status == 1  # one take failed
    for name in GOOD:
        assert (out / f"{name}.trc").read_bytes() == (takes / "ref" / f"{name}.trc").read_bytes()
    assert not (out / "bad.trc").exists()
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{n}.trc" for n in GOOD)
    errors = [line for line in captured.err.splitlines() if "error" in line]
    assert len(errors) == 1
    assert errors[0].startswith("openmocap: error: take bad: ")
    assert "frame_000007.png" in errors[0]
    table = captured.out.splitlines()
    assert table[0].split() == ["take", "frames", "markers", "residual", "px", "time", "s",
                                "status"]
    rows = {line.split()[0]: line.split() for line in table[1:-1]}
    assert set(rows) == {*GOOD, "bad"}
    assert rows["bad"][-1] == FAILED
    for name in GOOD:
        assert rows[name][1] == "30" and rows[name][-1] == OK
        assert 0 < float(rows[name][3]) < 1.0  # mean residual, px
    assert table[-1].startswith("6 takes: 5 done, 0 skipped, 1 failed")


def test_a_worker_killed_mid_batch_loses_no_take(takes: Path, tmp_path: Path) -> None:
    from distributed import Client

    from openmocap.batch import local_cluster

    killed = []

    with local_cluster(2) as cluster, Client(cluster) as client:
        pids = client.run(os.getpid)

        def kill_a_busy_worker(report) -> None:
            if killed:
                return
            busy = [w for w, keys in client.processing().items() if keys]
            if busy:
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed.append(busy[0])

        result = run_batch(_inputs(takes), out_dir=tmp_path, client=client,
                           on_done=kill_a_busy_worker)
    assert killed, "no worker was busy when the first take ended"
    status = {r.take.name: r.status for r in result.reports}
    assert status == {**dict.fromkeys(GOOD, OK), "bad": FAILED}
    for name in GOOD:
        assert (tmp_path / f"{name}.trc").read_bytes() == (
            takes / "ref" / f"{name}.trc").read_bytes()


def test_resume_skips_complete_outputs_only(takes: Path, tmp_path: Path, local_client) -> None:
    inputs = [str(takes / n) for n in GOOD[:3]]
    first = run_batch(inputs, out_dir=tmp_path, client=local_client)
    assert [r.status for r in first.reports] == [OK] * 3
    # A take stopped half-way leaves only its partial file: it is done again.
    (tmp_path / "b.trc").rename(tmp_path / "b.trc.partial")
    before = (tmp_path / "a.trc").stat().st_mtime_ns
    again = run_batch(inputs, out_dir=tmp_path, client=local_client, resume=True)
    assert [r.status for r in again.reports] == [SKIPPED, OK, SKIPPED]
    assert (tmp_path / "a.trc").stat().st_mtime_ns == before
    assert (tmp_path / "b.trc").read_bytes() == (takes / "ref" / "b.trc").read_bytes()
    assert again.exit_status == 0
    assert "3 takes: 1 done, 2 skipped, 0 failed" in summary_table(again)


def test_a_takes_own_calibration_wins(takes: Path, tmp_path: Path, local_client) -> None:
    # --calibration is b's rig: take a (wrong rig for it) keeps its own; a copy of b
    # without its own file uses the one given.
    rig = tmp_path / "rig.toml"
    shutil.copy(takes / "b" / "calibration.toml", rig)
    lacking = tmp_path / "b"
    shutil.copytree(takes / "b", lacking)
    (lacking / "calibration.toml").unlink()
    result = run_batch([takes / "a", lacking], BatchOptions(calibration=rig),
                       out_dir=tmp_path / "out", client=local_client)
    assert [r.status for r in result.reports] == [OK, OK]
    for name in "ab":
        assert (tmp_path / "out" / f"{name}.trc").read_bytes() == (
            takes / "ref" / f"{name}.trc").read_bytes()
    alone = run_batch([lacking], out_dir=tmp_path / "out2", client=local_client)
    assert alone.reports[0].status == FAILED
    assert "calibration file not found" in alone.reports[0].error


@pytest.mark.parametrize("argv, where", [
    (["--calibration", "nowhere.toml"], "nowhere.toml"),
    (["--chunks", "2", "--mode", "labelled"], "--chunks"),
    (["--workers", "0"], "--workers"),
    (["--format", "xyz"], "--format"),
])
def test_bad_options_exit_2_before_any_work(takes: Path, tmp_path: Path, argv, where,
                                            capsys: pytest.CaptureFixture) -> None:
    status = main(["batch", str(takes / "a"), "-o", str(tmp_path / "out"), "--quiet", *argv])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and where in err
    assert not (tmp_path / "out" / "a.trc").exists()


def test_two_takes_of_one_name_cannot_share_an_output_folder(takes: Path, tmp_path: Path,
                                                             capsys) -> None:
    shutil.copytree(takes / "a", tmp_path / "x" / "a")
    status = main(["batch", str(takes / "a"), str(tmp_path / "x" / "a"), "-o",
                   str(tmp_path / "out"), "--quiet"])
    assert status == 2
    assert "two takes of one name" in capsys.readouterr().err


# --- chunks ----------------------------------------------------------------------------------

def test_chunk_ranges_cover_the_take_with_overlaps() -> None:
    assert chunk_ranges(1000, 3, 100) == [(0, 0, 333), (233, 333, 666), (566, 666, 1000)]
    assert chunk_ranges(150, 4, 100) == [(0, 0, 150)]  # too short to split
    assert chunk_ranges(150, 4, 74) == [(0, 0, 75), (1, 75, 150)]
    # The first chunk goes on to settle + overlap.
    assert chunk_ranges(1000, 2, 100, settle=600) == [(0, 0, 700), (600, 700, 1000)]


def _chunk(start: int, names: list[str], xyz: np.ndarray) -> Chunk:
    seen = np.isfinite(xyz).all(axis=2)
    born = np.where(seen.any(axis=0), np.argmax(seen, axis=0), len(xyz))
    return Chunk(start, names, xyz, np.where(seen, 0.1, np.nan), born)


def test_stitch_maps_a_chunks_columns_by_the_points_they_share() -> None:
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(20, 4, 3)) * 100
    truth[:12, 3] = np.nan  # the 4th marker appears at frame 12
    truth[3:6, 1] = np.nan  # the 2nd is hidden for a while
    names = ["Head", "M001", "M002", "M003"]
    first = _chunk(0, names[:3], truth[:10, :3])
    # The second chunk tracks frames 6-19: its own column order and names.
    order = [2, 0, 3, 1]
    second = _chunk(6, ["M001", "M002", "M003", "M004"], truth[6:, order])
    out = stitch([first, second], reserved=["Head"])
    assert out.names == names
    np.testing.assert_array_equal(out.xyz, truth)
    seam = out.seams[0]
    assert (seam.matched, seam.new, seam.dropped, seam.differing) == (3, 1, 0, 0)


def _there_and_back(n_frames: int):
    """The packaged walk forwards, backwards, forwards... for ``n_frames`` at 100 Hz."""
    from dataclasses import replace

    from openmocap.motion.sources import default_motion, resample

    walk = resample(default_motion(), 100.0)
    one = np.concatenate([walk.xyz, walk.xyz[::-1][1:-1]])
    xyz = np.concatenate([one] * (n_frames // len(one) + 1))[:n_frames]
    return replace(walk, table=replace(walk.table, xyz=xyz))


def test_chunked_take_equals_the_whole_take(tmp_path: Path, local_client) -> None:
    """With the default overlap (the tracker's memory, short here) the stitched take is the
    whole take's, to the byte: names (labels and M###) and coordinates. A tracker that
    never forgets its rigid-pair statistics (``rigid_window_s = 1e6``, as they were before
    they had a window) gives 187 columns for 189 here, with the same overlap."""
    from openmocap.processing import process_take
    from openmocap.settings import Settings
    from openmocap.synthetic.take import render_take

    settings = Settings()
    settings.update({"tracks": {"forget_s": 0.1, "coast_s": 0.1, "rigid_window_s": 0.25}},
                    "test")
    take = render_take(tmp_path / "long", _there_and_back(1000), n_cameras=3, seed=0)
    (tmp_path / "whole").mkdir()
    process_take(take, tmp_path / "whole" / "long.trc", settings=settings)
    result = run_batch([take], BatchOptions(settings=settings), out_dir=tmp_path / "out",
                       client=local_client, chunking=Chunking(chunks=3))
    report = result.reports[0]
    assert report.status == OK and report.chunks == 3, report.error
    # The labels settle for 1 s, then the default overlap: 0.2 s, two blocks of 0.25 s, 1 s.
    assert [(s.start, s.owned, s.differing) for s in report.seams] == [(163, 333, 0),
                                                                       (496, 666, 0)]
    assert (tmp_path / "out" / "long.trc").read_bytes() == (
        tmp_path / "whole" / "long.trc").read_bytes()


def test_the_local_cluster_listens_on_this_machine_only() -> None:
    """Its dashboard shows the takes' paths: it, the scheduler and the workers serve on
    127.0.0.1 (the dashboard was on every interface)."""
    import psutil

    from openmocap.batch import local_cluster

    me = psutil.Process()

    def listening(processes) -> set:
        return {(c.laddr.ip, c.laddr.port) for p in processes
                for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}

    before = listening([me])  # other tests' servers in this process
    with local_cluster(1) as cluster:
        assert cluster.dashboard_link.startswith("http://127.0.0.1:")
        new = listening([me, *me.children(recursive=True)]) - before
    assert new and {ip for ip, _ in new} == {"127.0.0.1"}


def test_batch_says_where_its_dashboard_is(takes: Path, tmp_path: Path, capsys) -> None:
    status = main(["batch", str(takes / "a"), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert status == 0
    assert "openmocap: the batch's dashboard: http://127.0.0.1:" in capsys.readouterr().err
