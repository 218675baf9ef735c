"""The one exception type for bad input.

Anything a user can get wrong (a file, a value) raises :class:`InputError`;
the command line prints it as one line and exits with status 2.
"""

from __future__ import annotations

from os import PathLike


class InputError(Exception):
    """Bad input: ``str(err)`` is one line naming the file or value and the problem."""

    def __init__(self, where: str | PathLike[str], problem: str) -> None:
        # A name read from a file (a TOML key, a marker label) may hold a line break:
        # escaped here, so that the message stays one line whatever it quotes.
        self.where = _one_line(str(where))
        self.problem = _one_line(problem)
        super().__init__(f"{self.where}: {self.problem}")


_LINE_BREAKS = str.maketrans({c: repr(c)[1:-1] for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"})
"""Every character ``str.splitlines`` breaks at -> its escape (``"\\n"``)."""


def _one_line(text: str) -> str:
    return text.translate(_LINE_BREAKS)


class UnusableResult(Exception):
    """The run worked but its result is not usable (SPEC section 5, exit status 3).

    ``str(err)`` is one line saying why and what the likely cause is (the threshold,
    the cameras, the calibration); nothing is written under the final name unless the
    user asked for it (``--force``).
    """
