from pathlib import Path

import pytest

from openmocap.errors import InputError
from openmocap.settings import Settings, preset


def test_defaults_are_the_originals_tracker_and_accept_small_markers() -> None:
    s = Settings()
    assert (s.tracking.alpha, s.tracking.beta) == (1.0, 0.8)
    assert s.tracking.gate_px(640, 480) == pytest.approx(12.0)  # 1.5 % of the diagonal
    low, high = s.detection.area_limits(640, 480)
    assert low <= 2.0 and high >= 3.1416 * 20**2  # 2 px to 40 px across


def test_thesis_preset_keeps_the_original_values() -> None:
    s = preset("thesis")
    assert s.detection.threshold == 230
    assert s.detection.min_area_pct == 0.005 and s.detection.max_area_pct == 0.4
    low, _ = s.detection.area_limits(640, 480)
    assert low == pytest.approx(15.36)
    assert s.tracking.gate_px(640, 480) == pytest.approx(40.0)  # 5 % of the diagonal
    assert not s.tracking.feedback  # each camera tracks alone


def test_round_trip_through_toml(tmp_path: Path) -> None:
    s = Settings()
    s.detection.threshold = 120
    s.tracking.beta = 0.5
    s.plugins.detector = "mypkg.mod:MyDetector"
    s.save(tmp_path / "s.toml")
    assert Settings.load(tmp_path / "s.toml") == s


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[detection]\nthreshold = 300\n", "threshold must be 0-255"),
        ("[detection]\nthresold = 3\n", "unknown setting detection.thresold"),
        ("[tracker]\nalpha = 1\n", "unknown section [tracker]"),
        ("[tracking]\nalpha = 'x'\n", "tracking.alpha must be float"),
        ("[detection\n", "malformed TOML"),
    ],
)
def test_bad_settings_name_the_file_and_the_value(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        Settings.load(path)
    assert str(path) in str(info.value) and message in str(info.value)
