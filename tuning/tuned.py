"""The gains YAML's `tuned` section, strict: every key is one the export writes, each with its type.

The keys are the problem's (`Problem.tuned`; a subclass adds its fields, which its export
lists in `added_fields` so that every reader takes them) and the export's own
(`tuning.study.export`). An unknown key
or a value of the wrong type is refused with one line naming the key and the section,
and for a misspelt key the nearest valid one. The deeper checks (a trajectory's rows, a
requirement's text) stay where the replay reads them (`recorded_trajectory`,
`studies.simulate`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from controllers import CONTROLLERS
from controllers.closed_loop import START_POSES
from model.dae import FORMULATIONS
from model.disturbances import DISTURBANCE_KINDS
from model.errors import did_you_mean
from model.scenarios import SCENARIOS, Drive

from .objective import COSTS

Check = Callable[[Any], str | None]  # a value -> what was expected, or None when it is fine


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def number(lo: float = -math.inf, positive: bool = False, none: bool = False) -> Check:
    what = ("a positive number" if positive else "a number" if lo == -math.inf else f"a number >= {lo:g}") + \
        (" or null" if none else "")

    def check(v):
        if v is None and none:
            return None
        ok = _is_number(v) and (math.isnan(v) or ((v > 0) if positive else (v >= lo)))
        return None if ok else what
    return check


def integer(lo: int | None = None) -> Check:
    def check(v):
        ok = isinstance(v, int) and not isinstance(v, bool) and (lo is None or v >= lo)
        return None if ok else ("an integer" if lo is None else f"an integer >= {lo}")
    return check


def one_of(*choices: Any, none: bool = False) -> Check:
    def check(v):
        if v is None and none:
            return None
        ok = isinstance(v, (str, int)) and not isinstance(v, bool) and v in choices
        return None if ok else "one of " + ", ".join(map(str, choices)) + (" or null" if none else "")
    return check


def kind(t: type | tuple[type, ...], what: str, none: bool = False) -> Check:
    def check(v):
        if v is None and none:
            return None
        return None if isinstance(v, t) and not (t is not bool and isinstance(v, bool)) else what
    return check


class _Nested(Exception):
    """A fault inside a nested value: `where` (the keys down to it) and the message."""

    def __init__(self, where: str, message: str) -> None:
        super().__init__(message)
        self.where, self.message = where, message


def per_scenario(value: Check, what: str) -> Check:
    """A mapping scenario number -> value (YAML keys may be ints or their text)."""
    def check(v):
        if not isinstance(v, Mapping):
            return f"a mapping of scenario numbers to {what}"
        for k, x in v.items():
            if str(k) not in {str(s) for s in SCENARIOS}:
                raise _Nested(str(k), f"expected a scenario number ({', '.join(map(str, SCENARIOS))})")
            try:
                bad = value(x)
            except _Nested as exc:
                raise _Nested(f"{k}.{exc.where}" if exc.where else str(k), exc.message) from None
            if bad is not None:
                raise _Nested(str(k), f"expected {bad}, got {_shown(x)}")
        return None
    return check


def fields_of(known: Mapping[str, Check], what: str) -> Check:
    """A mapping with keys of `known`, each value checked."""
    def check(v):
        if not isinstance(v, Mapping):
            return f"a mapping of {what}"
        for k, x in v.items():
            if k not in known:
                raise _Nested(str(k), f"unknown key{did_you_mean(k, known)} (expected one of {', '.join(known)})")
            bad = known[k](x)
            if bad is not None:
                raise _Nested(str(k), f"expected {bad}, got {_shown(x)}")
        return None
    return check


def _scenarios(v):
    ok = isinstance(v, list) and v and all(isinstance(s, int) and not isinstance(s, bool) and s in SCENARIOS
                                           for s in v)
    return None if ok else f"a non-empty list of scenario numbers ({', '.join(map(str, SCENARIOS))})"


def _trajectory(v):
    return None if isinstance(v, (str, dict)) else "a trajectory name, or the mapping of a path or pick cycle"


def _drive(values: Mapping) -> str | None:
    """The Drive's own check of its values (a mapping of known fields)."""
    try:
        Drive(**values)
    except (TypeError, ValueError) as exc:
        raise _Nested("", str(exc)) from None  # its message names the field
    return None


def _strings(v):
    return None if isinstance(v, list) and all(isinstance(s, str) for s in v) else "a list of strings"


def _rows(v):
    return None if isinstance(v, list) and all(isinstance(r, dict) for r in v) else "a list of mappings"


_DRIVE = {f.name: (lambda x: None) for f in dataclasses.fields(Drive)}  # each known; values: _drive
_ROBUST = {"draws": integer(1), "cvar": number(none=True), "seed": integer(),
           "common_random_numbers": kind(bool, "true or false")}

PROBLEM_KEYS: dict[str, Check] = {  # Problem.tuned()'s form of the base Problem's fields
    "controller": lambda v: one_of(*CONTROLLERS)(v),  # as registered when the file is read
    "scenarios": _scenarios,
    "cost": one_of(*COSTS),
    "effort_weight": number(0.0),
    "multi_objective": kind(bool, "true or false"),
    "max_torque": number(positive=True, none=True),
    "trajectory": _trajectory,
    "start": one_of(*START_POSES),
    "duration": number(positive=True),
    "disturbance": lambda v: one_of(*DISTURBANCE_KINDS)(v) if not isinstance(v, Mapping)
    else per_scenario(one_of(*DISTURBANCE_KINDS), "disturbance kinds")(v),
    "disturbance_scale": number(0.0),
    "disturbance_seed": integer(),
    "formulation": one_of(*sorted(FORMULATIONS), none=True),
    "drive": per_scenario(lambda d: fields_of(_DRIVE, "drive fields")(d) or _drive(d), "drive fields"),
    "robust": lambda v: None if v is None else fields_of(_ROBUST, "robust draws' settings")(v),
    "requirements_stated": _strings,
    "settings": per_scenario(fields_of({"sample_rate": number(positive=True, none=True),
                                        "soft_start": number(0.0, none=True)}, "loop settings"), "loop settings"),
    "ran": per_scenario(kind(str, "a text"), "loop labels"),
}
EXPORT_KEYS: dict[str, Check] = {  # tuning.study.export's own
    "value": number(),
    "per_scenario": per_scenario(number(), "values"),
    "study": kind(str, "a study name"),
    "storage": kind(str, "a storage as shown"),
    "trial": integer(0),
    "trials_complete": integer(0),
    "meets_requirements": kind(bool, "true or false"),
    "requirements": _rows,
    "added_fields": _strings,  # the fields a Problem subclass added (written by its export; any reader takes them)
}


def tuned_schema(added: Iterable[str] = ()) -> dict[str, Check]:
    """Every key a `tuned` section may hold: the base Problem's, the export's, and `added`, the fields a Problem
    subclass adds (`Problem.added_fields()`), whose values are the subclass's to check."""
    return {**PROBLEM_KEYS, **EXPORT_KEYS, **{name: (lambda v: None) for name in added}}


def check_tuned(tuned: Mapping[str, Any], added: Iterable[str] = ()) -> str | None:
    """The first fault of a `tuned` section as `tuned.<key>: ...` (one line), or None; `added`: a Problem
    subclass's own fields."""
    schema = tuned_schema(added)
    added = tuned.get("added_fields")
    if isinstance(added, list):  # a subclass's export: its fields, which only the subclass can check
        schema.update({k: (lambda v: None) for k in added if isinstance(k, str) and k not in schema})
    for key, value in tuned.items():
        if not isinstance(key, str) or key not in schema:
            return f"tuned: unknown key {key!r}{did_you_mean(key, schema)}"
        try:
            bad = schema[key](value)
        except _Nested as exc:
            return f"tuned.{key}.{exc.where}: {exc.message}"
        if bad is not None:
            return f"tuned.{key}: expected {bad}, got {_shown(value)}"
    return None


def _shown(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."
