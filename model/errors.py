"""The one exception type for bad input.

A validation error names the field and what was expected; the commands map it to exit
code 2 with that one line. Every other failure at run time (a full disk, an unreachable
server, a solver that fails) is exit code 1, whatever its Python type.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Mapping

# what str.splitlines splits on, written as escapes: an error is one line whatever a user's value holds
_ONE_LINE = str.maketrans({c: c.encode("unicode_escape").decode() for c in
                           "\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"})


class _Named:
    """An error whose message names fields or arguments (`names`), which a command can say in its own terms."""

    def __init__(self, message: str = "", names: tuple[str, ...] = ()) -> None:
        super().__init__(str(message).translate(_ONE_LINE))  # a value quoted in it (a path) cannot break the line
        self.names = tuple(names)

    def in_terms(self, terms: Mapping[str, str]) -> str:
        """The message with each of its `names` that `terms` knows said as `terms[name]` (e.g. a flag). Quoted
        values and words of a path or file name (storage.log, /tmp/storage/) are left as they are."""
        parts = re.split(r"""('[^']*'|"[^"]*")""", str(self))  # odd parts: quoted values, kept
        for name in self.names:
            if name in terms:
                word = re.compile(rf"(?<![\w\-/.]){re.escape(name)}(?![\w\-/]|\.\w)")
                parts = [p if i % 2 else word.sub(lambda _m, n=name: terms[n], p) for i, p in enumerate(parts)]
        return "".join(parts)

    def said_in(self, terms: Mapping[str, str]):
        """This error (its type and attributes) with the message and names in `terms`."""
        other = copy.copy(self)
        other.args = (self.in_terms(terms),)
        other.names = tuple(terms.get(n, n) for n in self.names)
        return other


class InputError(_Named, ValueError):
    """Bad input: the message names the field and what was expected.

    Parameters
    ----------
    message : str
        One line, starting with the name of the field or argument at fault.
    names : tuple of str
        The field or argument names the message uses, so that a command can say them in its own terms
        (`in_terms`, `said_in`): a CLI maps them to its flags.
    """


class RunError(_Named, RuntimeError):
    """A failure at run time that the user can act on (a solver that failed, a server that cannot be
    reached); the message names the run or the resource (`names` as for InputError). Exit code 1."""


class RunWarning(RuntimeWarning):
    """Something at run time the user should know but the run survives (a storage hiccup, a trial another worker
    marked FAIL). A library warns; the commands print it as one line."""


def one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """`warnings.showwarning` for the commands: 'warning: <message>' on one line of stderr."""
    import sys

    print(f"warning: {message}", file=sys.stderr if file is None else file, flush=True)


def check_horizon(duration: float, dt: float | None = None, prefix: str = "") -> None:
    """Check a run's horizon and output step.

    Parameters
    ----------
    duration : float
        s, must be > 0.
    dt : float or None, optional
        Output step, s, must satisfy 0 < dt <= duration; None: not checked.
    prefix : str, optional
        Put before the field name in the message ("--" for flags).

    Raises
    ------
    InputError
        If either is not a finite number in its range.
    """
    import math

    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise InputError(f"{prefix}duration: expected a positive number of seconds, got {duration!r}")
    if dt is not None and not (isinstance(dt, (int, float)) and math.isfinite(dt) and 0 < dt <= duration):
        raise InputError(f"{prefix}dt: expected 0 < dt <= duration, got {dt!r}")


def did_you_mean(word: str, known) -> str:
    """' (did you mean 'x'?)' for the known word nearest a misspelt one (difflib's ratio >= 0.5, ignoring case:
    'cl' -> 'c1', 'l1' -> 'L1'), else ''."""
    import difflib

    names = {str(k).lower(): str(k) for k in known}
    near = difflib.get_close_matches(str(word).lower(), list(names), n=1, cutoff=0.5)
    return f" (did you mean {names[near[0]]!r}?)" if near and names[near[0]] != str(word) else ""
