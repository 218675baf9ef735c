"""Runs that reconstruct nothing say why and exit 3, leaving any earlier output alone
(SPEC section 5)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from openmocap.cli import main
from openmocap.settings import Settings


@pytest.fixture(scope="module")
def renders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from openmocap.synthetic.take import render_take

    root = tmp_path_factory.mktemp("unusable")
    return {"take": render_take(root / "take", n_cameras=3, n_frames=40),
            "other": render_take(root / "other", n_cameras=3, n_frames=10, seed=7)}


@pytest.fixture
def take(renders: dict[str, Path], tmp_path: Path) -> Path:
    return Path(shutil.copytree(renders["take"], tmp_path / "take"))


def run(take: Path, *extra: str, out: Path | None = None) -> tuple[int, Path]:
    out = out or take.with_name("out.trc")
    return main(["process", str(take), "-o", str(out), "--quiet", *extra]), out


@pytest.mark.parametrize(("extra", "cause"), [
    (["--threshold", "255"], "no camera found a marker at threshold 255"),
    (["--threshold", "0"], "no camera found a marker at threshold 0"),
    (["--threshold", "255", "--mode", "labelled"], "no camera found a marker"),
    (["--threshold", "255", "--format", "csv"], "no camera found a marker"),
    (["--threshold", "255", "--format", "c3d"], "no camera found a marker"),
    (["--threshold", "255", "--fill-gaps", "5"], "no camera found a marker"),
])
def test_nothing_found_exits_3_naming_the_cause_and_writes_nothing(take: Path, capsys, extra,
                                                                    cause):
    suffix = {"csv": ".csv", "c3d": ".c3d"}.get(extra[extra.index("--format") + 1]
                                                if "--format" in extra else "", ".trc")
    status, out = run(take, *extra, out=take.with_name("out" + suffix))
    err = capsys.readouterr().err
    assert status == 3
    assert err.startswith("openmocap: warning: no 3D point reconstructed: ") and cause in err
    assert "nothing written (--force writes it)" in err
    assert list(take.parent.glob("out*")) == []


def test_an_existing_output_is_left_untouched(take: Path):
    out = take.with_name("out.trc")
    out.write_text("an earlier, good result\n")
    status, _ = run(take, "--threshold", "255", out=out)
    assert status == 3 and out.read_text() == "an earlier, good result\n"
    assert not out.with_name("out.trc.partial").exists()


def test_force_writes_it_and_still_exits_3(take: Path, capsys):
    status, out = run(take, "--threshold", "255", "--force")
    assert status == 3 and out.exists()
    assert "no 3D point reconstructed" in capsys.readouterr().err


def test_one_camera_cannot_triangulate(take: Path, capsys):
    shutil.rmtree(take / "cam1")
    shutil.rmtree(take / "cam2")
    (take / "labels.toml").unlink()
    (take / "take.toml").write_text('rate = 100.0\ncameras = ["cam0"]\n')
    status, out = run(take)
    assert status == 3 and not out.exists()
    assert "1 camera cannot triangulate" in capsys.readouterr().err


def test_another_rigs_calibration_in_the_labelled_mode(take: Path, renders, capsys):
    shutil.copy(renders["other"] / "calibration.toml", take / "calibration.toml")
    status, out = run(take, "--mode", "labelled")
    err = capsys.readouterr().err
    assert status == 3 and not out.exists()
    assert "labelled markers two cameras measured triangulate" in err
    assert "belong to this take's rig?" in err


def test_the_good_take_still_exits_0(take: Path):
    for extra in ([], ["--mode", "labelled"]):
        status, out = run(take, *extra)
        assert status == 0 and out.exists()


def test_a_batch_reports_the_take_as_failed_with_the_cause(take: Path, tmp_path: Path):
    from openmocap.batch import FAILED, BatchOptions, run_take

    settings = Settings()
    settings.update({"detection": {"threshold": 255}}, "test")
    report = run_take(take, tmp_path / "batch.trc", BatchOptions(settings=settings))
    assert report.status == FAILED and not (tmp_path / "batch.trc").exists()
    assert report.error.startswith("no 3D point reconstructed: no camera found a marker")
