"""User-facing errors: bad input gets one clear line and exit status 2; tracebacks are for bugs."""
from __future__ import annotations

import difflib

__all__ = ["FishflowError", "ProblemList", "did_you_mean", "yaml_problem"]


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
