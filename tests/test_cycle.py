"""studies.cycle: the scan-then-bisect search on known feasibility functions, and the command end to end."""

import math

import pytest

from studies import cycle
from studies.cycle import CycleRun, shortest_cycle
from tuning.cli import run_cli


def fake(edges):
    """A feasibility function: feasible where cycle_time lies in one of the [lo, hi] intervals; counts calls."""
    calls = []

    def ev(tc):
        calls.append(tc)
        ok = any(lo <= tc <= hi for lo, hi in edges)
        return CycleRun(tc, ok, 0.0 if ok else math.nan, 0.0, 0.0, 0.0, "" if ok else "settle")
    return ev, calls


def test_the_bisection_finds_the_edge_below_the_shortest_feasible_grid_point():
    ev, calls = fake([(0.7312, 2.0)])
    best, runs = shortest_cycle(ev, 0.5, 1.5, scan=6, tol=1e-3)
    assert 0.7312 <= best <= 0.7312 + 1e-3
    assert len(runs) == len(calls) and calls[:6] == sorted(calls[:6], reverse=True)  # the scan, from the top
    ok = min(c for c in calls[:6] if c >= 0.7312)
    bad = max(c for c in calls[:6] if c < 0.7312)
    assert len(calls) - 6 == math.ceil(math.log2((ok - bad) / 1e-3))  # then halving to the tolerance


def test_a_non_monotone_feasibility_is_searched_below_the_shortest_feasible_grid_point():
    """Feasible on [0.9, 2] and again on an island [0.62, 0.75] that the grid hits: the island's edge is found."""
    ev, _ = fake([(0.9, 2.0), (0.62, 0.75)])
    best, _ = shortest_cycle(ev, 0.5, 1.5, scan=8, tol=1e-3)
    assert 0.62 <= best <= 0.621


def test_nothing_feasible_is_none():
    ev, _ = fake([])
    assert shortest_cycle(ev, 0.5, 1.5, scan=3)[0] is None


@pytest.mark.parametrize("argv, named", [(["--cycles", "0"], "--cycles"), (["--require", "rms<=1mrad"], "--require"),
                                         (["--scenario", "2"], "--tau-max")])
def test_bad_input_exits_2(capsys, argv, named):
    assert run_cli(cycle.main, argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and named in err


def test_the_command_prints_its_three_last_lines(capsys):
    """Scenario 1 (no disturbance): the default gains settle; a coarse two-point scan and one cycle each."""
    rc = run_cli(cycle.main, ["--controller", "bsmc", "--scenario", "1", "--tau-max", "30", "--scan", "2",
                              "--cycles", "1", "--tol", "0.5"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    keys = [line.split(":")[0] for line in out[-3:]]
    assert keys == ["shortest_cycle_s", "toppra_bound_s", "cycle_to_bound"]
    x, y, r = (float(line.split(":")[1]) for line in out[-3:])
    assert math.isfinite(x) and r == pytest.approx(x / y, rel=1e-5)
    assert any(line.startswith("shortest cycle: ") and f"{x:.4f} s" in line for line in out)
