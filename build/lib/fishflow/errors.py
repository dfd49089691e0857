"""User-facing errors: bad input gets one clear line and exit status 2; tracebacks are for bugs."""
from __future__ import annotations

import difflib
import math
import reprlib

__all__ = ["FishflowError", "ProblemList", "did_you_mean", "io_cause", "short", "yaml_problem"]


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


class _Short(reprlib.Repr):
    """reprlib stops at these sizes while it formats, so a value that stands for billions (YAML aliases)
    is never expanded to be shown; an integer too long to print (Python refuses over 4300 digits) is
    described instead."""

    def __init__(self, width):
        super().__init__()
        self.maxlevel = 3
        self.maxtuple = self.maxlist = self.maxarray = self.maxdict = self.maxset = self.maxfrozenset = 6
        self.maxdeque = 6
        self.maxstring, self.maxlong, self.maxother = max(20, width), 40, max(20, width)

    def repr_int(self, x, level):
        if x.bit_length() > 200:
            return f"<an integer of about {int(x.bit_length() * math.log10(2)) + 1} digits>"
        return super().repr_int(x, level)


def short(value, width: int = 80) -> str:
    """``repr(value)`` for a message, cut to at most ``width`` characters (``...`` where cut)."""
    text = _Short(width).repr(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def did_you_mean(name: str, choices, prefix: str = "", *, list_allowed: bool = True) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices``, or the allowed values when none is close
    (nothing with ``list_allowed=False``, for a message that lists them already).

    ``prefix`` (``"segment."``) is put before the names shown, not compared: a shared prefix would make
    every name look close.
    """
    choices = sorted(map(str, choices))
    close = difflib.get_close_matches(str(name), choices, n=1, cutoff=0.6)
    if close:
        return f"; did you mean '{prefix}{close[0]}'?"
    if list_allowed and len(choices) <= 30:
        return f" (allowed: {', '.join(prefix + c for c in choices)})"
    return ""


def yaml_problem(e) -> str:
    """A YAML parse error on one line: ``line 3, column 7: found unexpected end of stream``."""
    mark = getattr(e, "problem_mark", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return where + str(getattr(e, "problem", None) or e).replace("\n", " ")


# Storage clients raise their own types over the socket's OSError (botocore's EndpointConnectionError
# over aiohttp's), s3fs turns a refused request into a PermissionError with the client's error as its
# cause, and an exception sent back from a dask worker loses its cause chain on the way.
_IO_MODULES = ("botocore", "aiobotocore", "aiohttp", "s3fs", "gcsfs", "adlfs")


def _from_storage_client(e):
    return type(e).__module__.split(".")[0] in _IO_MODULES


def io_cause(e: BaseException):
    """The I/O failure behind ``e``, or None for anything else (a bug, bad input, a lost scheduler).

    An I/O failure is an exception from a storage client, or an OSError that a system call
    raised (it carries an errno: a disk that is full, a file or folder that went away, a refused
    connection), or an OSError caused by a storage client. An OSError without an errno that no
    storage client caused is a library's report about its own data (zarr's FileNotFoundError for
    an array name it does not know) and stays a bug. The chain is followed through ``__cause__``,
    and through ``__context__`` unless the raiser suppressed it (``raise ... from None``).
    """
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, FishflowError):
            return None
        if _from_storage_client(e):
            return e
        if isinstance(e, OSError) and type(e).__module__.split(".")[0] != "distributed":
            cause = e.__cause__
            if e.errno is not None or (cause is not None and _from_storage_client(cause)):
                return e
        e = e.__cause__ if e.__cause__ is not None else (None if e.__suppress_context__ else e.__context__)
    return None
