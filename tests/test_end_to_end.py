"""The foundation's acceptance: a rendered CMU walk, processed, scored, read by OpenSim."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openmocap.cli import main
from openmocap.evaluation import evaluate_take
from openmocap.output.trc import read_trc


@pytest.fixture(scope="module")
def walk(fixtures: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    take = tmp_path_factory.mktemp("e2e") / "131_01"
    motion = fixtures / "cmu" / "131_01.bvh"
    assert main(["render", str(take), "--motion", str(motion), "--cameras", "4",
                 "--frames", "300", "--quiet"]) == 0
    output = take.with_name("131_01.trc")
    assert main(["process", str(take), "--quiet"]) == 0
    return take, output


def test_named_markers_are_sub_millimetre_and_never_jump(walk: tuple[Path, Path]) -> None:
    take, output = walk
    report = evaluate_take(take, output)
    print(report.summary())
    assert report.errors.shape[0] == 300 and len(report.names) >= 20
    assert report.median_error_mm <= 1.0
    assert report.reconstructed_fraction >= 0.95
    assert report.jumps == 0


def test_opensim_reads_the_trc(walk: tuple[Path, Path]) -> None:
    import opensim

    take, output = walk
    ours = read_trc(output)
    table = opensim.TimeSeriesTableVec3(str(output))
    assert table.getNumColumns() == len(ours.names)
    assert list(table.getColumnLabels()) == ours.names
    assert table.getNumRows() == 300
    assert float(table.getTableMetaDataAsString("DataRate")) == 100.0
    assert table.getTableMetaDataAsString("Units") == "mm"
    times = np.array(table.getIndependentColumn())
    np.testing.assert_allclose(times, np.arange(300) / 100.0, atol=1e-9)
    values = np.array([[list(table.getRowAtIndex(r)[c].to_numpy()) for c in
                        range(table.getNumColumns())] for r in range(table.getNumRows())])
    missing = np.isnan(ours.xyz)
    assert missing.any(), "the occluded take should leave some markers missing"
    np.testing.assert_array_equal(np.isnan(values), missing)
    np.testing.assert_allclose(values[~missing], ours.xyz[~missing], atol=1e-3)
