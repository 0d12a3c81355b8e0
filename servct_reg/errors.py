"""The one exception type for bad input.

Every problem with a user's file or argument is raised as :class:`InputError`,
whose message is one line naming the file and what is wrong. The CLI prints that
line and exits with status 2; library users can catch it.
"""

from __future__ import annotations

import os

#: Names shown in one error or warning line; the rest are counted.
LISTED = 3


class InputError(ValueError):
    """Bad input: an unreadable file, a wrong shape, a NaN, an inconsistent value.

    Parameters
    ----------
    source : str or os.PathLike or None
        The file (or argument name) the problem is in.
    problem : str
        What is wrong, in a few words.
    """

    def __init__(self, source, problem: str):
        self.source = None if source is None else os.fspath(source)
        self.problem = " ".join(str(problem).split())
        message = self.problem if self.source is None else f"{self.source}: {self.problem}"
        super().__init__(message)

    def __reduce__(self):
        # Rebuilt from its two parts (not the joined message), so that it crosses a
        # process boundary (a Dask worker's failure) as itself.
        return type(self), (self.source, self.problem)


def listed(names, limit: int = LISTED) -> str:
    """The first ``limit`` names joined by commas, and how many more: ``"a, b, c and 4 more"``.

    Keeps an error line short however many files share the problem.
    """
    names = [str(n) for n in names]
    more = len(names) - limit
    return ", ".join(names[:limit]) + (f" and {more} more" if more > 0 else "")
