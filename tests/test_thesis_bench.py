"""Smoke test of benchmarks/thesis_chapter5.py: the reduced run writes every table, with numbers.

Runs the ``--quick`` sizes (a few frames per experiment); it checks that the report
and the summary are complete and finite, not how fast anything is.
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "thesis_chapter5.py"
HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None


def _load():
    spec = importlib.util.spec_from_file_location("thesis_chapter5", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["thesis_chapter5"] = module
    spec.loader.exec_module(module)
    return module


bench = _load()


def _section(text: str, title: str) -> str:
    start = text.index(title)
    end = text.find("\n## ", start + len(title))
    return text[start:] if end < 0 else text[start:end]


def _cells(line: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]


def _numbers(block: str) -> list[float]:
    return [float(v) for v in re.findall(r"(?<![\w.])-?\d+\.\d+", block)]


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str]:
    out = tmp_path_factory.mktemp("report")
    summary = out / "summary.md"
    path = bench.run(out, bench.QUICK, figures=HAS_MATPLOTLIB, summary=summary,
                     log=lambda _: None)
    return out, path.read_text(), summary.read_text()


def test_report_has_the_five_parts(report: tuple[Path, str, str]) -> None:
    _, text, _ = report
    for title in ("## Summary", "## 1. Table 5.3", "## 2. Tables 5.4 and 5.5",
                  "## 3. Tables 5.6–5.8", "## 4. Figures 5.8 and 5.9"):
        assert title in text, f"missing section {title!r}"
    for caption in ("**Table 5.4**", "**Table 5.5**", "**Table 5.6**", "**Table 5.7**",
                    "**Table 5.8**", "**Figure 5.8.**", "**Figure 5.9.**"):
        assert caption in text, f"missing {caption}"


def test_summary_rows_are_finite_and_quote_the_thesis(report: tuple[Path, str, str]) -> None:
    _, text, summary = report
    assert _section(text, "## Summary").strip() in summary
    rows = [_cells(line) for line in summary.splitlines() if line.startswith("| Table")
            or line.startswith("| Figure")]
    figures = {r[0] for r in rows}
    assert {"Table 5.3", "Table 5.4", "Table 5.5", "Table 5.6", "Table 5.8", "Figure 5.8",
            "Figure 5.9"} <= figures
    for row in rows:
        assert len(row) == len(bench.SUMMARY_HEADER), row
        ours = [c for c in (row[3], row[5]) if c != "n/a"]
        assert ours, f"no measurement of ours in {row}"
        assert all(np.isfinite(float(c)) for c in ours), row
    quoted = {r[1]: r[2] for r in rows}
    assert quoted["máximo: distance to the arc (px)"] == "0.254"
    assert quoted["largest per-frame total (ms)"] == "37.000"


def test_tables_hold_finite_numbers(report: tuple[Path, str, str]) -> None:
    _, text, _ = report
    for title in ("## 1. Table 5.3", "## 2. Tables 5.4 and 5.5", "## 3. Tables 5.6–5.8",
                  "## 4. Figures 5.8 and 5.9"):
        block = _section(text, title)
        assert "Not run" not in block, block[:300]
        numbers = _numbers(block)
        assert len(numbers) > 10 and np.isfinite(numbers).all(), title
    table_5_3 = _section(text, "## 1. Table 5.3")
    row = next(_cells(line) for line in table_5_3.splitlines()
               if line.startswith("| Mediana de X"))
    # The quoted thesis values, then ours: the marker sits where the thesis's centroid was.
    assert row[1] == "133.167"
    assert abs(float(row[3]) - 133.167) < 0.2 and abs(float(row[4]) - 133.167) < 0.2


def test_figures_are_written_when_matplotlib_is_there(report: tuple[Path, str, str]) -> None:
    out, text, _ = report
    names = ("fig5_1_centroid_x.png", "fig5_2_pendulum.png", "fig5_4_structure.png",
             "fig5_8_stage_time.png", "fig5_9_cameras.png")
    for name in names:
        if HAS_MATPLOTLIB:
            assert (out / name).stat().st_size > 1000, name
            assert f"]({name})" in text
        else:
            assert not (out / name).exists()
    if not HAS_MATPLOTLIB:
        assert "not drawn (matplotlib is not installed)" in text


def test_structure_is_table_5_6() -> None:
    """The 3D scene's markers are at table 5.6's distances (quoted, metres)."""
    points = bench.structure_points()
    distances = bench.distance_matrix(points) / 1000.0
    assert np.abs(distances - bench.THESIS["t5_6"]).max() < 0.001


def test_circle_fit_and_ratio_reading_recover_known_answers() -> None:
    angles = np.linspace(-0.3, 0.3, 50)
    xy = np.column_stack([318.0 + 500.0 * np.sin(angles), -187.0 + 500.0 * np.cos(angles)])
    assert np.allclose(bench.fit_circle(xy), (318.0, -187.0, 500.0), atol=1e-6)
    # Section 5.3.4's reading of the thesis's own tables gives its quoted median.
    spread = bench.ratio_spread(bench.normalised_ratios(bench.THESIS["t5_7"],
                                                        bench.THESIS["t5_6"]))
    assert abs(spread["median"] - bench.THESIS["t5_8_median"]) < 0.001
