import numpy as np
import pytest
from checks import assert_png

from controllers import BSMCGains
from controllers.lyapunov import errors_along, v2dot
from studies.paper import main


@pytest.mark.parametrize("law", ["bsmc", "bsmc-lyap"])
def test_analytic_v2dot_matches_the_derivative_of_v2_along_a_run(loops, law):
    """V2 = |e1|^2/2 + |S2|^2/2 differentiated numerically along a nominal run."""
    g = BSMCGains()
    loop = loops[law]
    res = loop.run(g, scenario=1, duration=0.6, dt=1e-4)
    e1, e2 = errors_along(res, loop.reference, g)
    S2 = np.asarray(g.mu) * e1 + e2
    V = 0.5 * np.sum(e1**2, axis=1) + 0.5 * np.sum(S2**2, axis=1)
    dV = np.gradient(V, res.t, edge_order=2)
    ana = v2dot(law, e1, e2, g)
    k = slice(50, -50)  # away from the t = 0 spike and the ends
    err = np.abs(dV[k] - ana[k])
    assert np.max(err / (np.abs(ana[k]) + 1e-3)) < 2e-2
    assert np.all(ana[k] < 0)


def test_paper_command_writes_figures_and_tables(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--duration", "1.5"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    for n in ["fig4_disturbance.png", "fig5_trajectory_s1.png", "fig6_joint_errors_s1.png",
              "fig7_joint_angles_s1.png", "fig8_trajectory_s2.png", "fig9_joint_errors_s2.png",
              "fig10_joint_angles_s2.png", "lyapunov_along_runs.png", "lyapunov_sweep.png"]:
        assert n in names
        assert_png(tmp_path / n)
    assert "convergence.md" in names
    md = (tmp_path / "convergence.md").read_text()
    assert "about 0.6" in md and "Lyapunov" in md
    out = capsys.readouterr().out
    assert "6-D random sweep" in out


def test_eq36_v2dot_turns_positive_only_far_out():
    g = BSMCGains()
    rng = np.random.default_rng(1)
    x = rng.standard_normal((20000, 6))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    assert np.all(v2dot("bsmc", 1.0 * x[:, :3], 1.0 * x[:, 3:], g) < 0)  # negative at unit error norm
    far = np.zeros((1, 3))
    far[0, 1] = 6.0
    e2 = np.zeros((1, 3))
    e2[0, 1] = -3.0
    assert v2dot("bsmc", far, e2, g)[0] > 0  # and positive at several radians (docs/controllers.md)
    assert v2dot("bsmc-lyap", far, e2, g)[0] < 0
