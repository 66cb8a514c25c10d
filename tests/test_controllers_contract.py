"""One contract, run against every registered controller (a law with states of its own takes them as
a fifth input, xc, before k)."""

import math

import casadi as ca
import numpy as np
import pytest

from controllers import CONTROLLERS, GainsError
from model import DeltaParams

NAMES = list(CONTROLLERS)


def law_inputs(cls) -> list[str]:
    return ["t", "theta", "dtheta", "k"] if cls.n_state == 0 else ["t", "theta", "dtheta", "xc", "k"]


def call_law(ctrl, t, th, dth, k, xc=None):
    """The law's command; a law with states gets xc (zero if not given)."""
    if ctrl.n_state == 0:
        return np.asarray(ctrl.law(t, th, dth, k)).ravel()
    return np.asarray(ctrl.law(t, th, dth, np.zeros(ctrl.n_state) if xc is None else xc, k)).ravel()


@pytest.mark.parametrize("name", NAMES)
def test_interface(name, loops):
    cls = CONTROLLERS[name]
    loop = loops[name]
    law = loop.law.law
    assert isinstance(law, ca.Function)
    assert law.name_in() == law_inputs(cls)
    assert law.name_out() == ["tau"]
    assert law.size_in(law.n_in() - 1) == (cls.gains_cls.size(), 1)
    assert law.size_out(0) == (3, 1)
    if cls.n_state:
        assert law.size_in(3) == (cls.n_state, 1)
    # what the loops call, for every law: (tau, xc') from (t, theta, theta', xc, k), xc empty for a static law
    dyn = loop.law.dynamics
    assert dyn.name_in() == ["t", "theta", "dtheta", "xc", "k"] and dyn.name_out() == ["tau", "xc_dot"]
    assert dyn.size_in(3) == dyn.size_out(1) == (cls.n_state, 1)
    assert loop.nx == loop.form.nx + cls.n_state  # the loop's differential states: the plant's, then xc
    g = cls.default_gains()
    tau = call_law(loop.law, 0.3, [0.3, 0.4, 0.5], [0.1, 0.0, -0.1], g.vector())
    assert np.all(np.isfinite(tau))
    # gains round-trip through their vector and dict forms
    assert cls.gains_cls.from_vector(g.vector()) == g
    assert cls.gains_cls.from_dict(g.to_dict()) == g


# a plant the controllers must not see: heavier arms, forearms and platform, and a payload
HEAVY = DeltaParams(m1=0.6, m2=0.55, mp=0.5, I_ly=0.03, m_load=0.25)


def random_points(loop, n=8, seed=0):
    """(t, theta, theta') near the reference: ~0.05 rad and ~0.5 rad/s off it per joint."""
    rng = np.random.default_rng(seed)
    for t in rng.uniform(0.0, 10.0, n):
        th, dth, _ = (np.asarray(v).ravel() for v in loop.reference.joint(t))
        yield t, th + rng.normal(0.0, 0.05, 3), dth + rng.normal(0.0, 0.5, 3)


@pytest.mark.parametrize("name", NAMES)
def test_law_sees_only_the_measurements_and_its_own_model(name, loops, closed_loop):
    from model.scenarios import get_scenario

    nominal = loops[name]  # plant = controller model = the paper's
    heavy = closed_loop(name, params=HEAVY, nominal=DeltaParams())  # same controller model, another plant
    wrong = closed_loop(name, params=HEAVY, nominal=HEAVY)  # the controller given the heavy model
    cls = CONTROLLERS[name]
    for loop in (nominal, heavy):
        law = loop.law.law
        assert law.name_in() == law_inputs(cls) and law.n_in() == len(law_inputs(cls))
        assert not law.has_free()  # nothing but its inputs: no plant state, no platform, no parameters
        assert not loop.law.dynamics.has_free()
    k = cls.default_gains().vector()
    p = heavy.parameters(cls.default_gains(), get_scenario(1))
    rng = np.random.default_rng(1)
    for t, th, dth in random_points(nominal):
        xc = rng.normal(0.0, 2.0, cls.n_state)  # the law's own states, if any
        tau = call_law(nominal.law, t, th, dth, k, xc)
        np.testing.assert_array_equal(call_law(heavy.law, t, th, dth, k, xc), tau)
        # the model matters: a law built on the heavy model gives other torques (so the check above can fail)
        assert np.max(np.abs(call_law(wrong.law, t, th, dth, k, xc) - tau)) > 1e-3 * np.max(np.abs(tau))
        # in the closed loop, the command is that law of the measured joints (and of its own states, which
        # follow the plant's in x), whatever the plant's platform
        x = np.zeros(heavy.nx)
        x[heavy.form.i_theta], x[heavy.form.i_dtheta], x[heavy.i_xc] = th, dth, xc
        z = np.full(heavy.form.nz, 0.123)  # not the platform of th: a law reading the plant's z would differ
        tau_cmd = np.asarray(heavy.outputs(t, x, z, p)[4]).ravel()
        np.testing.assert_allclose(tau_cmd, tau, rtol=1e-12, atol=1e-12 * np.max(np.abs(tau)))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_gain_validation_names_gain_and_joint(name, bad):
    cls = CONTROLLERS[name].gains_cls
    field = cls.diagonal[-1]
    vals = list(getattr(cls(), field))
    vals[1] = bad
    with pytest.raises(GainsError, match=rf"^{field}\[joint 2\]"):
        cls(**{field: tuple(vals)})


@pytest.mark.parametrize("name", NAMES)
def test_gain_validation_wrong_length_and_unknown(name):
    cls = CONTROLLERS[name].gains_cls
    field = cls.diagonal[0]
    with pytest.raises(GainsError, match=rf"^{field}: expected 3 entries"):
        cls(**{field: (1.0, 2.0)})
    with pytest.raises(GainsError, match="unknown gain 'zeta'"):
        cls.from_dict({"zeta": [1, 2, 3]})


@pytest.mark.parametrize("name", [n for n in NAMES if n != "pd"])
def test_model_based_laws_track_exactly_from_the_reference(name, loops):
    res = loops[name].run(scenario=1, start="reference", duration=10.0, dt=1e-2)
    assert np.max(np.abs(res.err)) <= 1e-6


def test_pd_from_the_reference_stays_close(loops):
    # PD has no feedforward, so it cannot track exactly; it stays within a few mrad
    res = loops["pd"].run(scenario=1, start="reference", duration=10.0, dt=1e-2)
    assert 1e-5 < np.max(np.abs(res.err)) < 5e-3


# Worst joint's RMS error after 1 s on the circle, scenario 2, 3 s, default gains, as measured [mrad]:
# pd 0.40, bsp 5.15, bsmc 0.75, bsmc-lyap 0.75, ctc 6.15, stsmc 0.020. The bound is each law's own, 1.5 x that.
CIRCLE_RMS = {"pd": 0.40e-3, "bsp": 5.15e-3, "bsmc": 0.75e-3, "bsmc-lyap": 0.75e-3, "ctc": 6.15e-3, "stsmc": 0.020e-3}


def test_circle_bounds_cover_every_controller():
    assert set(CIRCLE_RMS) == set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_every_controller_runs_on_the_circle(name, closed_loop):
    from model.scenarios import LoopSettings

    res = closed_loop(name, LoopSettings(trajectory="circle")).run(scenario=2, duration=3.0, dt=1e-2)
    rms = res.metrics()["rms_err_after_1s"].max()
    assert np.all(np.isfinite(res.theta))
    assert rms < 1.5 * CIRCLE_RMS[name], f"{name}: {1e3 * rms:.3g} mrad"


# ------------------------------------------------------------------ what the tables, figures and tuner look up
def test_registry_order_is_the_tables_order():
    assert NAMES == ["pd", "bsp", "bsmc", "bsmc-lyap", "ctc", "stsmc"]


@pytest.mark.parametrize("name", NAMES)
def test_label_units_and_ranges(name):
    from tuning.space import SPACES

    cls = CONTROLLERS[name]
    assert isinstance(cls.label, str) and cls.label.strip()
    gains = cls.gains_cls.diagonal + cls.gains_cls.scalars
    assert set(cls.units) == set(gains) and all(isinstance(cls.units[g], str) and cls.units[g] for g in gains)
    assert set(cls.search_space) == set(cls.gains_cls.diagonal)  # every diagonal gain is tuned, no scalar is
    assert SPACES[name] == dict(cls.search_space)
    d = cls.default_gains()
    for g, (lo, hi) in cls.search_space.items():
        assert 0.0 < lo < hi < math.inf
        assert all(lo <= v <= hi for v in getattr(d, g)), (g, getattr(d, g))


@pytest.fixture
def toy_slot(monkeypatch):
    """CONTROLLERS without "toy" after the test, whatever the test registered under it: setitem's undo deletes a
    key that was absent, and the placeholder goes at once so that a class can register itself there."""
    monkeypatch.setitem(CONTROLLERS, "toy", None)
    del CONTROLLERS["toy"]
    return "toy"


def toy_gains():
    from dataclasses import dataclass
    from typing import ClassVar

    from controllers import Gains

    @dataclass(frozen=True)
    class ToyGains(Gains):
        diagonal: ClassVar[tuple[str, ...]] = ("kp",)
        scalars: ClassVar[tuple[str, ...]] = ("soft",)
        kp: tuple[float, float, float] = (5.0, 5.0, 5.0)
        soft: float = 0.5

    return ToyGains


def toy_class(gains_cls, **changes):
    """A P law with gravity compensation, defined as a controller file would define it; changes replace or (None)
    drop its class attributes."""
    import types

    from controllers import Controller

    attrs = {"name": "toy", "gains_cls": gains_cls, "label": "Toy P", "search_space": {"kp": (1.0, 100.0)},
             "units": {"kp": "N m/rad", "soft": "rad"},
             "torque": lambda self, s, k: -k["kp"] * s["e1"] + s["gbar"]}
    attrs.update(changes)
    attrs = {a: v for a, v in attrs.items() if v is not None}
    return types.new_class("Toy", (Controller,), {"register": True}, lambda ns: ns.update(attrs))


def test_a_new_controller_file_is_all_it_takes(toy_slot):
    import optuna

    from controllers import get_controller
    from tuning.space import SPACES, gains_to_params, params_to_gains, suggest

    assert toy_slot not in CONTROLLERS
    toy = toy_class(toy_gains())
    assert get_controller("toy") is toy and list(CONTROLLERS)[-1] == "toy"
    assert SPACES["toy"] == {"kp": (1.0, 100.0)}
    params = {"kp_1": 2.0, "kp_2": 30.0, "kp_3": 99.0}
    g = suggest(optuna.trial.FixedTrial(params), "toy")
    assert isinstance(g, toy.gains_cls) and g.kp == (2.0, 30.0, 99.0) and g.soft == 0.5
    assert gains_to_params("toy", g) == params and params_to_gains("toy", params) == g


@pytest.mark.parametrize("changes, needle", [
    ({"label": None}, "sets no label"),
    ({"label": " "}, "label must be a non-empty string"),
    ({"search_space": {}}, "no range for gain 'kp'"),
    ({"search_space": {"kp": (1.0, 100.0), "soft": (0.1, 1.0)}}, "'soft' is not a diagonal gain"),
    ({"search_space": {"kp": (100.0, 1.0)}}, r"expected finite 0 < low < high, got \(100.0, 1.0\)"),
    ({"search_space": {"kp": (0.0, 100.0)}}, "expected finite 0 < low < high"),
    ({"search_space": {"kp": (1.0, 4.0)}}, r"default kp\[joint 1\] = 5.0 outside \[1.0, 4.0\]"),
    ({"units": {"kp": "N m/rad"}}, "no unit for gain 'soft'"),
    ({"units": {"kp": "N m/rad", "soft": "rad", "kd": "N m s/rad"}}, "units: unknown gain 'kd'"),
    ({"name": "pd"}, "name 'pd' is taken by PD"),
], ids=["no-label", "blank-label", "missing-range", "scalar-range", "low-above-high", "zero-low",
        "default-outside", "missing-unit", "unknown-unit", "taken-name"])
def test_a_controller_file_with_a_gap_is_refused(toy_slot, changes, needle):
    before = dict(CONTROLLERS)
    with pytest.raises(TypeError, match=needle):
        toy_class(toy_gains(), **changes)
    assert CONTROLLERS == before  # nothing registered


def test_an_unregistered_subclass_is_taken_wherever_a_name_is():
    """A Controller subclass defined without register=True (a throwaway: PD with twice its command, under PD's
    name) is what ClosedLoop, shared_loop and simulate build, in the continuous and in the sampled loop; it enters
    no catalog, and shared_loop keeps it under the class, not under the name it shares with PD."""
    from controllers import PD, simulate
    from controllers.closed_loop import ClosedLoop, shared_loop
    from model.scenarios import get_scenario

    class TwicePD(PD):
        def torque(self, s, k):
            return 2 * super().torque(s, k)

    before = dict(CONTROLLERS)
    for sc in (get_scenario(1), get_scenario(3)):  # continuous; sampled at 1 kHz with a one-sample delay
        pd, twice = shared_loop("pd", sc.settings), shared_loop(TwicePD, sc.settings)
        assert twice is not pd and twice is shared_loop(TwicePD, sc.settings)
        assert type(twice.law) is TwicePD and twice.controller_cls is TwicePD and twice.controller == "pd"
        a, b = twice.run(scenario=sc, duration=0.1), pd.run(scenario=sc, duration=0.1)
        assert np.max(np.abs(b.tau0)) > 1.0  # a command to double
        np.testing.assert_allclose(a.tau0, 2 * b.tau0, rtol=1e-12)
    mine = ClosedLoop(TwicePD, controller_options={"gravity_compensation": False})
    assert type(mine.law) is TwicePD and not mine.law.gravity_compensation
    run, ref = (simulate(c, scenario=1, duration=0.05, dt=1e-2) for c in (TwicePD, "pd"))
    np.testing.assert_allclose(run.tau_cmd[0], 2 * ref.tau_cmd[0], rtol=1e-12)
    assert CONTROLLERS == before and TwicePD not in CONTROLLERS.values()
