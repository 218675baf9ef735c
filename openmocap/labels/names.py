"""A plain names file: one marker name per line (``#`` starts a comment)."""

from __future__ import annotations

from pathlib import Path

from openmocap.errors import InputError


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
