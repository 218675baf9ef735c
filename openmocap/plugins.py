"""Finding the class that implements each stage.

A stage is named in the settings or on the command line by one of:

- a built-in name (``"threshold"``, ``"alpha-beta"``, ``"svd"``, ``"trc"``);
- the name of an entry point in the group ``openmocap.<kind>s`` (for example
  ``openmocap.detectors``), which a researcher's own package declares in its
  ``pyproject.toml``;
- ``package.module:Class`` (importable), or ``path/to/file.py:Class``.

The class must subclass the stage's base class.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from importlib.metadata import entry_points
from pathlib import Path

from openmocap.errors import InputError

BASES = {
    "camera": "openmocap.cameras.base:Camera",
    "detector": "openmocap.tracking.base:Detector",
    "tracker": "openmocap.tracking.base:Tracker2D",
    "calibrator": "openmocap.calibration.base:Calibrator",
    "reconstructor": "openmocap.reconstruction.base:Reconstructor",
    "writer": "openmocap.output.base:MarkerWriter",
}

BUILTINS: dict[str, dict[str, str]] = {
    "camera": {},
    "detector": {"threshold": "openmocap.tracking.threshold:ThresholdDetector"},
    "tracker": {"alpha-beta": "openmocap.tracking.alpha_beta:AlphaBetaTracker"},
    "calibrator": {},
    "reconstructor": {
        "svd": "openmocap.reconstruction.svd:SVDReconstructor",
        "tracks": "openmocap.reconstruction.tracking:TrackingReconstructor",
    },
    "writer": {
        "trc": "openmocap.output.trc:TRCWriter",
        "c3d": "openmocap.output.c3d:C3DWriter",
        "csv": "openmocap.output.csv:CSVWriter",
        "bvh": "openmocap.output.bvh:BVHWriter",
    },
}


def group(kind: str) -> str:
    """The entry-point group of a kind of stage: ``openmocap.detectors`` and so on."""
    return f"openmocap.{kind}s"


def available(kind: str) -> list[str]:
    """Built-in and installed names for ``kind``."""
    names = list(BUILTINS[kind])
    names += [ep.name for ep in entry_points(group=group(kind)) if ep.name not in names]
    return names


def load_class(kind: str, spec: str, where: str | None = None) -> type:
    """The class for ``spec`` (see the module docstring), checked against the base class."""
    if kind not in BASES:
        raise ValueError(f"unknown kind {kind!r}; kinds: {', '.join(BASES)}")
    where = where or f"--{kind}"
    if spec in BUILTINS[kind]:
        cls = _import(BUILTINS[kind][spec], where)
    elif ":" in spec:
        cls = _import(spec, where)
    else:
        found = [ep for ep in entry_points(group=group(kind)) if ep.name == spec]
        if not found:
            raise InputError(
                where,
                f"no {kind} named {spec!r} (available: {', '.join(available(kind))}; "
                "or give module:Class)",
            )
        try:
            cls = found[0].load()
        except Exception as err:  # a broken plugin must not look like our bug
            raise InputError(where, f"entry point {spec!r} failed to load: {err}") from None
    base = _import(BASES[kind], where)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise InputError(where, f"{spec!r} is not a subclass of {base.__module__}.{base.__name__}")
    return cls


def _import(spec: str, where: str) -> type:
    module_name, _, attr = spec.rpartition(":")
    if not module_name or not attr:
        raise InputError(where, f"{spec!r} is not of the form module:Class")
    try:
        if module_name.endswith(".py"):
            module = _import_file(Path(module_name), where)
        else:
            module = importlib.import_module(module_name)
    except InputError:
        raise
    except Exception as err:
        raise InputError(where, f"cannot import {module_name!r}: {err}") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise InputError(where, f"{module_name!r} has no {attr!r}") from None


def _import_file(path: Path, where: str) -> object:
    if not path.is_file():
        raise InputError(where, f"no such file {str(path)!r}")
    name = f"openmocap_plugin_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
