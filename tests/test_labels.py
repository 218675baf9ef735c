from pathlib import Path

import numpy as np
import pytest

from openmocap.errors import InputError
from openmocap.labels.labels_file import bind_labels, label_names, read_labels, write_labels
from openmocap.labels.names import read_names


def test_labels_round_trip_with_names_that_need_quoting(tmp_path: Path) -> None:
    labels = {"cam0": {"Head": (312.4, 88.1), "L.Wrist 2": (401.0, 250.2)},
              "cam1": {"Head": (290.7, 95.0), "Spine": (10.0, 20.0)}}
    write_labels(tmp_path / "labels.toml", labels)
    assert read_labels(tmp_path / "labels.toml") == labels
    assert label_names(labels) == ["Head", "L.Wrist 2", "Spine"]


def test_spec_example_reads(tmp_path: Path) -> None:
    path = tmp_path / "labels.toml"
    path.write_text('[cam0]\nHead = [312.4, 88.1]\nLeftWrist = [401.0, 250.2]\n'
                    '[cam1]\nHead = [290.7, 95.0]\n')
    assert read_labels(path)["cam0"]["LeftWrist"] == (401.0, 250.2)


@pytest.mark.parametrize(("text", "message"), [
    ("[cam0]\nHead = [1.0]\n", "must be [x, y]"),
    ("Head = [1.0, 2.0]\n", "must be a table"),
    ("[cam0\n", "malformed TOML"),
    ("", "names no POI"),
])
def test_bad_labels_name_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "labels.toml"
    path.write_text(text)
    with pytest.raises(InputError, match="labels.toml") as info:
        read_labels(path)
    assert message in str(info.value)


def test_binding_is_global_and_gated() -> None:
    pois = np.array([[100.0, 100.0], [104.0, 100.0], [300.0, 300.0]])
    # Both clicks are nearest POI 0; the global assignment gives B the other one.
    clicks = {"A": (100.5, 100.0), "B": (101.0, 100.0), "C": (500.0, 400.0)}
    assert bind_labels(clicks, pois, max_distance=10.0) == {"A": 0, "B": 1}


def test_names_file(tmp_path: Path) -> None:
    path = tmp_path / "names.txt"
    path.write_text("Head\n\n# a comment\nLeftWrist  # trailing\n")
    assert read_names(path) == ["Head", "LeftWrist"]
    path.write_text("Head\nHead\n")
    with pytest.raises(InputError, match="line 2: name 'Head' repeats"):
        read_names(path)
