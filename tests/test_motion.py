"""The user's motion (docs/motion.md): a CSV path written by hand, the pick cycle, the motion metrics and
requirements, bad files refused with exit 2, a YAML that replays and generates C without the file."""

import shutil
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.interpolate as si

from controllers.results import PLACE_BAND, motion_metrics
from model import DeltaRobot
from model import trajectories as tr
from model.motion import PEAK_ACCEL, PickCycle, TablePath, profile_np
from model.trajectories import make_reference, resolve_trajectory
from studies import simulate as sim_cmd
from tuning import Problem, ProblemError
from tuning import search as search_cmd
from tuning.cli import run_cli
from tuning.requirements import RequirementError, parse_requirement

HAND = Path(__file__).parent / "data" / "hand_path.csv"  # written by hand: seven rows around home, an extra column


def newton_ik(robot, p, theta0=0.3):
    """Joint angles for p by Newton's method on the closure constraint f(theta, p) = 0 (not the closed form)."""
    th = np.full(3, theta0)
    for _ in range(50):
        f = np.asarray(robot.constraint(th, p)).ravel()
        if np.max(np.abs(f)) < 1e-16:
            break
        th = th - np.linalg.solve(np.asarray(robot.phi_a(th, p)), f)
    return th


def test_the_reference_of_a_hand_written_csv_passes_through_every_row():
    path = TablePath.from_csv(HAND)
    robot = DeltaRobot()
    ref = make_reference(path, robot)
    for t, *p in path.rows:
        th = np.asarray(ref.joint(t)[0]).ravel()
        assert np.max(np.abs(th - newton_ik(robot, np.array(p)))) < 1e-9
        assert np.max(np.abs(np.asarray(ref.cartesian(t)[0]).ravel() - p)) < 1e-12
    # at rest at the first and last rows, and held after the last
    for t in (0.0, path.end_time, path.end_time + 1.0):
        _, v, a = (np.asarray(x).ravel() for x in ref.cartesian(t))
        assert np.max(np.abs(v)) < 1e-12 and np.max(np.abs(a)) < 1e-9


def test_the_spline_is_scipys_clamped_quintic_and_its_acceleration_is_continuous():
    path = TablePath.from_csv(HAND)
    a = path.array
    rest = [(1, np.zeros(3)), (2, np.zeros(3))]  # velocity and acceleration zero at both ends
    ref = si.make_interp_spline(a[:, 0], a[:, 1:], k=5, bc_type=(rest, rest))
    ts = np.linspace(0, path.end_time, 3001)
    t = ca.SX.sym("t")
    p = path.path(t)
    F = ca.Function("F", [t], [p, ca.jacobian(ca.jacobian(p, t), t)])
    P, A = (np.asarray(v).T for v in F.map(len(ts))(ts))
    assert np.max(np.abs(P - ref(ts))) < 1e-10
    assert np.max(np.abs(A - ref(ts, 2))) < 1e-6
    for tk in a[1:-1, 0]:  # the acceleration from both sides of a row
        left, right = (np.asarray(F(tk + e)[1]).ravel() for e in (-1e-9, 1e-9))
        assert np.max(np.abs(left - right)) < 1e-5


def test_the_pick_cycle_is_rest_to_rest_with_the_stated_strokes_and_period():
    c = PickCycle(cycle_time=1.2, dwell=0.15)
    moves = c.moves()
    assert [m.name for m in moves] == ["up at pick", "across", "down at place", "up at place", "back", "down at pick"]
    assert moves[-1].t0 + moves[-1].duration + c.dwell == pytest.approx(c.lead_in.duration + c.cycle_time)
    ts = np.linspace(0, 4, 40001)
    P, V, A = (c.sample(ts, k) for k in range(3))
    assert np.max(np.abs(np.diff(A, axis=0))) < 5.0  # no jump in the acceleration (m/s^2 per 0.1 ms)
    assert np.allclose(P[0], tr.HOME) and np.allclose(V[0], 0)
    for ta in c.place_arrivals(4.0):
        w = (ts >= ta) & (ts <= ta + c.dwell)
        assert np.allclose(P[w], c.place_point, atol=1e-12) and np.allclose(V[w], 0, atol=1e-12)
    assert np.ptp(P[:, 0]) == pytest.approx(0.305) and np.ptp(P[ts > c.lead_in.duration, 2]) == pytest.approx(0.025)
    # the profile: its acceleration by central differences of its position, against the trapezoid's closed form:
    # v peaks at A (1/2 - d) and rises point-symmetrically, so s(1) = A (1/2 - d) / 2 = 1, A = 16/3 for d = 1/8
    u = np.linspace(0, 1, 200001)
    h = u[1] - u[0]
    s = profile_np(u, 0)
    assert np.max(np.abs(np.diff(s, 2) / h**2)) == pytest.approx(16 / 3, rel=1e-4) == PEAK_ACCEL
    assert np.trapezoid(profile_np(u, 1), u) == pytest.approx(1.0, abs=1e-9)
    with pytest.raises(ValueError, match="closes"):
        PickCycle(up=0.025, down=0.010)
    flat = PickCycle(up=0.0, down=0.0)  # no lift: across and back only, rest to rest
    assert [m.name for m in flat.moves()] == ["across", "back"]
    assert np.all(np.isfinite(flat.sample(np.linspace(0, 3, 3001))))


def test_motion_metrics_of_a_known_response():
    """A synthetic run: the platform arrives 20 ms late with a decaying overshoot; settle and overshoot by hand."""
    c = PickCycle(cycle_time=1.0)
    t = np.arange(0, c.lead_in.duration + 2 * c.cycle_time, 1e-3)
    ref = c.sample(t)
    p = ref.copy()
    first = []  # the largest excursion is at the window's first grid point, up to 1 ms after the arrival
    for ta in c.place_arrivals(t[-1]):
        w = (t >= ta - 1e-9) & (t <= ta + c.dwell + 1e-9)
        tau = t[w] - ta
        p[w, 2] -= 5e-4 * np.exp(-tau / 0.01)  # 0.5 mm below, decaying with 10 ms
        first.append(5e-4 * np.exp(-tau[0] / 0.01))
    m = motion_metrics(t, p, ref, c)
    expect = 0.01 * np.log(5e-4 / PLACE_BAND)  # when 0.5 mm e^(-t/10 ms) falls below 0.1 mm
    assert len(m.settle) == 2
    assert np.all(np.abs(m.settle - expect) <= 1.5e-3)
    assert np.allclose(m.overshoot, first, rtol=1e-9) and np.allclose(m.cart_peak, first, rtol=1e-9)
    p[(t > c.place_arrivals(t[-1])[1])] += np.array([0, 0, 1e-3])  # the second cycle never settles
    assert np.isnan(motion_metrics(t, p, ref, c).worst()["settle"])


def test_motion_requirements_parse_and_are_refused_per_joint_or_off_the_pick_cycle():
    assert parse_requirement("settle<=30ms").bound == pytest.approx(0.03)
    assert parse_requirement("cart_peak<=0.5").bound == pytest.approx(5e-4)  # a bare length is mm
    r = parse_requirement("s3:overshoot<=20um")
    assert parse_requirement(str(r)) == r
    with pytest.raises(RequirementError, match="not per joint"):
        parse_requirement("settle_1<=0.03")
    with pytest.raises(ProblemError, match="pick cycle"):
        Problem(scenarios=(2,), requirements=("settle<=0.03",))
    assert Problem(scenarios=(2,), requirements=("cart_peak<=1mm",)).requirements[0].metric == "cart_peak"
    with pytest.raises(ProblemError, match="no complete pick cycle") as exc:
        Problem(scenarios=(3,), trajectory=PickCycle(cycle_time=2.0), duration=1.05, requirements=("settle<=0.05",))
    assert exc.value.field == "duration"


def test_simulate_refuses_settle_off_the_pick_cycle(capsys):
    assert run_cli(sim_cmd.main, ["--scenario", "3", "--duration", "2", "--require", "settle<=0.05"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "pick cycle" in err


def test_a_study_records_the_path_itself_and_names_it_by_its_content(tmp_path):
    path = tmp_path / "p.csv"
    shutil.copy(HAND, path)
    p = Problem(scenarios=(2,), trajectory=str(path), duration=3.0)
    cfg = p.config()["trajectory"]
    assert cfg["kind"] == "table" and cfg["rows"][2] == [0.9, 0.1, 0.05, -0.68]
    assert p.study_name().endswith(f"-csv-{cfg['sha256'][:8]}-T3")
    assert resolve_trajectory(cfg) == p.trajectory
    shutil.copy(path, tmp_path / "renamed.csv")  # the same rows under another name: the same study
    assert Problem(scenarios=(2,), trajectory=str(tmp_path / "renamed.csv"), duration=3.0).config() == p.config()
    path.write_text(HAND.read_text().replace("0.12,-0.03", "0.12,-0.02"))
    assert Problem(scenarios=(2,), trajectory=str(path), duration=3.0).study_name() != p.study_name()


BAD = {  # case -> (file text, what the line must name)
    "missing column": ("t,x,z\n0,0,-0.7\n1,0.1,-0.7\n", "missing column y"),
    "NaN": ("t,x,y,z\n0,0,0,-0.7\n1,nan,0,-0.7\n", "row 3"),
    "not a number": ("t,x,y,z\n0,0,0,-0.7\n1,abc,0,-0.7\n", "row 3"),
    "t not increasing": ("t,x,y,z\n0,0,0,-0.7\n1,0.1,0,-0.7\n1,0.05,0,-0.7\n", "row 4"),
    "an empty row between rows": ("t,x,y,z\n0,0,0,-0.7\n\n1,0.1,0,-0.7\n\n", "row 3"),
    "a column twice": ("t,x,y,z,x\n0,0,0,-0.7,1\n1,0.1,0,-0.7,2\n", "column x appears 2 times"),
    "a field past the header": ("t,x,y,z\n0,0,0,-0.7\n1,0.1,0,-0.7,5\n", "row 3: 5 fields"),
    "millimetres": ("t,x,y,z\n0,0,0,-700\n1,100,0,-700\n", "in m, not mm"),
    "t not from 0": ("t,x,y,z\n0.5,0,0,-0.7\n1,0.1,0,-0.7\n", "row 2"),
    "too few rows": ("t,x,y,z\n0,0,0,-0.7\n", "1 row(s)"),
    "unreachable row": ("t,x,y,z\n0,0,0,-0.2\n1,0,0,-0.7\n", "row 2 (t = 0.0000 s)"),
    # both rows reachable (z = -0.447 m on the axis, 1 mm below the reach); the spline rises above them between
    "unreachable between rows": ("t,x,y,z\n0,0,0,-0.7\n0.3,0,0,-0.447\n0.4,0,0,-0.447\n0.7,0,0,-0.7\n",
                                 "between rows 3 and 4"),
}


@pytest.mark.parametrize("case", list(BAD))
@pytest.mark.parametrize("command", ["studies.simulate", "tuning.search"])
def test_a_bad_file_exits_2_with_one_line_naming_the_row_and_writes_nothing(tmp_path, monkeypatch, capsys, case,
                                                                            command):
    text, named = BAD[case]
    (tmp_path / "bad.csv").write_text(text)
    monkeypatch.chdir(tmp_path)
    main = {"studies.simulate": sim_cmd.main, "tuning.search": search_cmd.main}[command]
    argv = ["--trajectory", "bad.csv", "--scenario", "2"]
    rc = run_cli(main, argv)
    cap = capsys.readouterr()
    assert rc == 2, cap
    assert len(cap.err.strip().splitlines()) == 1 and named in cap.err and "--trajectory" in cap.err, cap.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_the_library_names_the_row_and_the_singularity_check_bites(tmp_path, monkeypatch):
    (tmp_path / "bad.csv").write_text(BAD["unreachable row"][0])
    with pytest.raises(ProblemError, match="row 2") as exc:
        Problem(scenarios=(2,), trajectory=str(tmp_path / "bad.csv"))
    assert exc.value.field == "trajectory"
    # a threshold below the workspace's conditioning: every pose counts as near-singular, the first row first
    monkeypatch.setattr(tr, "SINGULAR_COND", 1.5)
    with pytest.raises(ProblemError, match=r"row 2 \(t = 0.0000 s\): near-singular"):
        Problem(scenarios=(2,), trajectory=str(HAND))


@pytest.fixture(scope="module")
def tuned_on_csv(tmp_path_factory):
    """tuning.search on a copy of the hand-written file (a few trials, 3 s), then the copy deleted."""
    d = tmp_path_factory.mktemp("csv")
    shutil.copy(HAND, d / "path.csv")
    return d


def test_a_yaml_tuned_on_a_csv_replays_to_the_same_verdict_and_generates_c_without_the_file(
        tuned_on_csv, monkeypatch, capsys):
    d = tuned_on_csv
    monkeypatch.chdir(d)
    assert run_cli(search_cmd.main, ["--trajectory", "path.csv", "--scenario", "2", "--trials", "8",
                                     "--duration", "3", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    (yaml_path,) = (d / "runs").glob("*.yaml")
    (d / "path.csv").unlink()
    assert run_cli(sim_cmd.main, ["--gains", str(yaml_path), "--scenario", "2", "--duration", "3"]) == 0
    replay = capsys.readouterr()
    assert "note:" not in replay.err  # the YAML's path is the replay's: nothing differs

    def rows(text):  # the verdict table's rows after its header, without the label column's name
        lines = text.splitlines()
        i = next(k for k, line in enumerate(lines) if "metric [unit]" in line)
        return [line.split() for line in lines[i + 1:i + 11]]

    assert rows(out) == rows(replay.out)
    assert "csv-" in replay.out.splitlines()[0]

    from studies import codegen
    from studies.codegen import LawSpec, c_name, find_compiler

    if find_compiler() is None:
        pytest.skip("no C compiler")
    from test_codegen import N_STATES, cc, close, own_law, random_states

    assert codegen.main(["--gains", str(yaml_path), "--out", str(d / "c")]) == 0
    n = c_name("bsmc")
    cc("-fPIC", "-shared", "-o", f"{n}.so", f"{n}.c", "-lm", cwd=d / "c")
    ext = ca.external(n, str(d / "c" / f"{n}.so"))
    spec = LawSpec.from_yaml(yaml_path)
    law = own_law("bsmc", trajectory=spec.trajectory)
    t, theta, dtheta = random_states(N_STATES)
    t = t * (3.5 / 10.0)  # the path's span and its hold
    k = np.tile(spec.gains.vector()[:, None], (1, N_STATES))
    tau = np.asarray(law.dynamics.map(N_STATES)(t, theta, dtheta, np.zeros((0, N_STATES)), k)[0])
    got = np.asarray(ext.map(N_STATES)(t, theta, dtheta))
    assert close(got, tau, 1e-10) < 1e-10
