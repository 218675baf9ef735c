"""Reading the project's TOML files with errors that name the file."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from openmocap.errors import InputError


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The parsed file; a missing or malformed one raises :class:`InputError`.

    ``what`` names the kind of file in the message ("calibration file").
    """
    path = Path(path)
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise InputError(path, f"{what} not found") from None
    except IsADirectoryError:
        raise InputError(path, f"{what} expected, found a folder") from None
    except OSError as err:
        raise InputError(path, f"cannot read {what}: {err.strerror or err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise InputError(path, f"malformed TOML: {err}") from None
    except RecursionError:
        raise InputError(path, "malformed TOML: arrays or tables nested too deeply") from None
