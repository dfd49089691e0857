"""User-facing errors: bad input gets one clear line and exit status 2; tracebacks are for bugs."""
from __future__ import annotations

import difflib

__all__ = ["FishflowError", "ProblemList", "did_you_mean", "io_cause", "yaml_problem"]


class FishflowError(Exception):
    """An error in what the user gave (file, parameter, flow): reported as one line, exit status 2."""


class ProblemList(FishflowError):
    """Several problems found together, reported with a count."""

    def __init__(self, where: str, problems: list[str]):
        self.where = where
        self.problems = list(problems)
        n = len(self.problems)
        head = f"{n} problem{'s' if n != 1 else ''} in {where}: "
        super().__init__(head + "; ".join(self.problems))


def did_you_mean(name: str, choices) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices``, or the allowed values when none is close."""
    choices = sorted(map(str, choices))
    close = difflib.get_close_matches(str(name), choices, n=1, cutoff=0.6)
    if close:
        return f"; did you mean '{close[0]}'?"
    if len(choices) <= 12:
        return f" (allowed: {', '.join(choices)})"
    return ""


def yaml_problem(e) -> str:
    """A YAML parse error on one line: ``line 3, column 7: found unexpected end of stream``."""
    mark = getattr(e, "problem_mark", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return where + str(getattr(e, "problem", None) or e).replace("\n", " ")


# Storage clients raise their own types over the socket's OSError (botocore's EndpointConnectionError
# over aiohttp's), and an exception sent back from a dask worker loses its cause chain on the way.
_IO_MODULES = ("botocore", "aiobotocore", "aiohttp", "s3fs", "gcsfs", "adlfs")


def io_cause(e: BaseException):
    """The I/O failure behind ``e``: ``e`` itself or the first exception in its cause/context chain
    that is an OSError or comes from a storage client; None for anything else (a bug, bad input)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, FishflowError):
            return None
        if isinstance(e, OSError) or type(e).__module__.split(".")[0] in _IO_MODULES:
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None
