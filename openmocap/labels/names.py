"""Marker names: a plain names file (one marker name per line, ``#`` starts a comment), and
the names the tracker gives markers nobody named."""

from __future__ import annotations

import re
from pathlib import Path

from openmocap.errors import InputError

UNNAMED = re.compile(r"M\d{3,}")
"""The tracker's names for markers no label names: ``M001``, ``M002``, ... (SPEC section 4)."""


def is_unnamed(name: str) -> bool:
    """Whether ``name`` is one the tracker gave (``M001``...), not a label."""
    return UNNAMED.fullmatch(name) is not None


def read_names(path: str | Path) -> list[str]:
    """The names in file order; blank lines and comments are skipped."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(path, "names file not found") from None
    except UnicodeDecodeError:
        raise InputError(path, "names file is not text") from None
    names: list[str] = []
    for number, line in enumerate(text.splitlines(), start=1):
        name = line.split("#", 1)[0].strip()
        if not name:
            continue
        if name in names:
            raise InputError(path, f"line {number}: name {name!r} repeats")
        names.append(name)
    if not names:
        raise InputError(path, "names file holds no names")
    return names
