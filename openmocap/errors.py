"""The one exception type for bad input.

Anything a user can get wrong (a file, a value) raises :class:`InputError`;
the command line prints it as one line and exits with status 2.
"""

from __future__ import annotations

from os import PathLike


class InputError(Exception):
    """Bad input: ``str(err)`` is one line naming the file or value and the problem."""

    def __init__(self, where: str | PathLike[str], problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class UnusableResult(Exception):
    """The run worked but its result is not usable (SPEC section 5, exit status 3).

    ``str(err)`` is one line saying why and what the likely cause is (the threshold,
    the cameras, the calibration); nothing is written under the final name unless the
    user asked for it (``--force``).
    """
