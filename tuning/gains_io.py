"""The gains YAML: export (atomic, plain floats) and a validating loader.

    controller: bsmc
    gains: {mu: [..3], eta: [..3], c1: [..3], c2: [..3], phi: 1.0}
    tuned: {scenarios: [2], cost: ise, ..., trial: 57, trials_complete: 200}
    model: {...}   # the DeltaParams it was tuned on
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from controllers import CONTROLLERS, Gains, get_controller
from model import DeltaParams
from model.errors import InputError, did_you_mean
from model.params import read_yaml, write_text_atomic

TOP_KEYS = ("controller", "gains", "tuned", "model")


class GainsFileError(InputError):
    """A gains YAML that does not validate; the message names the file and the field."""


@dataclass
class GainsFile:
    controller: str
    gains: Gains
    tuned: dict[str, Any] = field(default_factory=dict)
    model: DeltaParams | None = None

    def to_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"controller": self.controller, "gains": self.gains.to_dict()}
        if self.tuned:
            doc["tuned"] = _plain(self.tuned)
        if self.model is not None:
            doc["model"] = self.model.to_dict()
        return doc

    def write(self, path: str | os.PathLike[str]) -> Path:
        path = Path(path)
        write_text_atomic(path, yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None))
        return path


def _plain(obj: Any) -> Any:
    """numpy scalars and tuples to plain YAML types."""
    if isinstance(obj, dict):
        return {(k if isinstance(k, (str, int)) else str(k)): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):
        return obj.item()
    return obj


def recorded_trajectory(gf: GainsFile | None, path: str | os.PathLike[str] = "") -> Any:
    """The trajectory the YAML records (`tuned.trajectory`: a name, or a path's rows or pick cycle), checked;
    None for no file or an older file without one. Raises GainsFileError naming the file and the key."""
    from model.trajectories import resolve_trajectory

    if gf is None or gf.tuned.get("trajectory") is None:
        return None
    try:
        return resolve_trajectory(gf.tuned["trajectory"], "tuned.trajectory")
    except InputError as exc:
        text = str(exc)
        raise GainsFileError(f"{path}: {text if text.startswith('tuned.') else 'tuned.trajectory: ' + text}") \
            from None


def recorded_start(gf: GainsFile | None, path: str | os.PathLike[str] = "") -> str | None:
    """The start pose the YAML records (`tuned.start`), checked; None where it records none."""
    from controllers.closed_loop import START_POSES

    start = None if gf is None else gf.tuned.get("start")
    if start is not None and start not in START_POSES:
        raise GainsFileError(f"{path}: tuned.start: expected one of {', '.join(START_POSES)}, got {start!r}")
    return start


def recorded_drive(gf: GainsFile | None, scenario: int, flaggable: Iterable[str]) -> dict[str, Any]:
    """The drive and loop settings the YAML records for `scenario` (its `drive` and `settings` sections) where they
    differ from the scenario's own, for the fields in `flaggable` (those a command's flags set): the overrides that
    rebuild the conditions the gains were tuned on. Empty for no file, another scenario, or an older file."""
    import dataclasses

    from model.scenarios import get_scenario

    if gf is None:
        return {}
    pick = lambda section: (gf.tuned.get(section) or {}).get(scenario, (gf.tuned.get(section) or {}).get(  # noqa: E731
        str(scenario)))
    drive, settings = pick("drive"), pick("settings")
    if drive is None and settings is None:
        return {}
    sc = get_scenario(scenario)
    own = dataclasses.asdict(sc.drive)
    out: dict[str, Any] = {}
    for k in flaggable:
        if drive is not None and k in own:
            if k in drive:
                value = drive[k]
            elif isinstance(own[k], bool) or own[k] is None:
                value = False if isinstance(own[k], bool) else None  # the export leaves out None and False
            else:
                continue  # left out: None or 0, which the file does not tell apart
            if value != own[k]:
                out[k] = value
        elif settings is not None and k in settings and settings[k] != getattr(sc.settings, k, settings[k]):
            out[k] = settings[k]
    return out


def load_gains(path: str | os.PathLike[str], controller: str | None = None, problem_cls: type | None = None
               ) -> GainsFile:
    """Load and validate; `controller` is the one the caller expects (None: any). Every section is strict: an
    unknown key or a value of the wrong type raises GainsFileError naming the file, the section and the key (with
    the nearest valid key for a misspelt one); `tuned` holds what the export writes for `problem_cls` (default
    tuning.Problem; a subclass adds its fields, tuning/tuned.py)."""
    path = Path(path)
    doc = read_yaml(path, GainsFileError)
    if not isinstance(doc, dict):
        raise GainsFileError(f"{path}: expected a mapping with keys {', '.join(TOP_KEYS)}")
    unknown = sorted(set(map(str, doc)) - set(TOP_KEYS))
    if unknown:
        raise GainsFileError(f"{path}: unknown key {unknown[0]!r}{did_you_mean(unknown[0], TOP_KEYS)} "
                             f"(expected {', '.join(TOP_KEYS)})")
    name = doc.get("controller")
    if not isinstance(name, str) or name not in CONTROLLERS:  # a list is no name (and unhashable)
        raise GainsFileError(f"{path}: controller: expected one of {', '.join(CONTROLLERS)}, got {name!r}")
    if controller is not None and name != controller:
        raise GainsFileError(f"{path}: controller: the file holds gains for {name!r}, not {controller!r}")
    if "gains" not in doc:
        raise GainsFileError(f"{path}: gains: missing")
    try:
        gains = get_controller(name).gains_cls.from_dict(doc["gains"], source="gains")
    except ValueError as exc:  # the message names the field already ("gains: unknown gain 'etta'")
        msg = str(exc)
        raise GainsFileError(f"{path}: {msg if msg.startswith('gains') else 'gains: ' + msg}") from None
    except OverflowError:  # Gains' float() of an int beyond a float (a 400-digit YAML number)
        raise GainsFileError(f"{path}: gains: a number beyond a float's range") from None
    try:
        model = DeltaParams.from_dict(doc["model"], source="model") if doc.get("model") is not None else None
    except ValueError as exc:
        raise GainsFileError(f"{path}: model: {exc}") from None
    tuned = doc.get("tuned") or {}
    if not isinstance(tuned, dict):
        raise GainsFileError(f"{path}: tuned: expected a mapping")
    from .tuned import check_tuned

    fault = check_tuned(tuned, problem_cls.added_fields() if problem_cls is not None else ())
    if fault is not None:
        raise GainsFileError(f"{path}: {fault}")
    if tuned.get("controller", name) != name:
        raise GainsFileError(f"{path}: tuned.controller: {tuned['controller']!r}, but the file's gains are for "
                             f"{name!r}")
    return GainsFile(name, gains, tuned, model)
