"""The numbered scenarios shared by every command (design.md Sec. 6)."""

from __future__ import annotations

from dataclasses import dataclass

from .disturbances import DisturbanceSpec


@dataclass(frozen=True)
class Scenario:
    number: int
    name: str
    disturbance: DisturbanceSpec
    description: str


SCENARIOS: dict[int, Scenario] = {
    1: Scenario(1, "nominal", DisturbanceSpec("none"), "exact model, no disturbance"),
    2: Scenario(2, "disturbed", DisturbanceSpec("paper"), "unknown joint-torque disturbance (design.md Sec. 4)"),
}


def get_scenario(number: int, disturbance: str | None = None, seed: int = 0, scale: float = 1.0) -> Scenario:
    """Scenario `number`; `disturbance` (paper | random | none) replaces its own profile."""
    try:
        sc = SCENARIOS[int(number)]
    except (KeyError, ValueError, TypeError):
        raise ValueError(
            f"scenario: {number!r} does not exist, expected one of {', '.join(map(str, SCENARIOS))}"
        ) from None
    kind = sc.disturbance.kind if disturbance in (None, "scenario") else disturbance
    return Scenario(sc.number, sc.name, DisturbanceSpec(kind, scale, seed), sc.description)
