"""Stability certificates (eq. 26, Figs. 4-5): the LMI core, the shipped configuration, a
weight set that must be refused, and `rigctl verify`."""

import argparse
import dataclasses
import itertools
import json
import subprocess
import sys

import numpy as np
import pytest

from rigctl.analysis import full_loop as full_loop_module
from rigctl.analysis import lmi
from rigctl.analysis import verify as verify_module
from rigctl.analysis.full_loop import (
    BOX_CORNERS,
    ISSUE_GROUPS,
    MISMATCHES,
    NODES,
    PARAMETER_GROUPS,
    RHO_MAX,
)
from rigctl.analysis.lmi import check_lyapunov, lyapunov_lmi
from rigctl.analysis.verify import (
    CONTROLLER_NODES,
    OBSERVER_NODES,
    certify,
    closed_loop_matrices,
    controller_vertices,
    grid_points,
    observer_error_matrices,
    observer_vertices,
    operating_range,
    register,
    summary,
)
from rigctl.params import CONFIG_DIR

from .conftest import SCENARIOS
from .test_full_loop import printed_observer


def rotation(angle, radius):
    c, s = np.cos(angle), np.sin(angle)
    return radius * np.array([[c, -s], [s, c]])


def congruent_eigs(m, d):
    """Eigenvalues of D M D: the signs of M's (Sylvester), without the units' spread."""
    return np.linalg.eigvalsh(d[:, None] * m * d[None, :])


def assert_decreases(matrices, p_of, corners, gamma, theta=None):
    """Plain numpy, written apart from lmi.check_lyapunov: P(c) > 0 at every corner c and
    A_i' P(c) A_i - γ² P(θ_i) <= 0 for every matrix and corner."""
    d = 1.0 / np.sqrt(np.diag(p_of(np.zeros(corners.shape[1]))))
    for c in corners:
        assert congruent_eigs(p_of(c), d).min() > 0.0
    for i, a in enumerate(matrices):
        p_i = p_of(np.zeros(corners.shape[1]) if theta is None else theta[i])
        for c in corners:
            assert congruent_eigs(a.T @ p_of(c) @ a - gamma**2 * p_i, d).max() <= 1e-9


def vertex_loops(paper, weights):
    """A_c at the controller's 2² paper vertices, each with its own SDRE gain."""
    pts = grid_points(operating_range(paper.model).box(), CONTROLLER_NODES)
    args = (paper.model, weights, paper.t_s_s)
    return closed_loop_matrices(
        controller_vertices(pts, closed_loop_matrices(pts, *args)[1]), *args
    )[0]


# --------------------------------------------------------------------------- the LMI core


def test_common_lyapunov_function_of_contractions_is_found_and_checked():
    mats = np.stack([rotation(0.3, 0.9), rotation(1.0, 0.9), np.diag([0.5, 0.9])])
    r = lyapunov_lmi(mats)
    assert r.certified and r.solver == "CLARABEL" and r.status.startswith("optimal")
    assert 0.9 - 1e-9 <= r.rate <= 0.9 + 2e-3  # all normal: P = I gives exactly 0.9
    p0 = r.p[0]
    assert np.linalg.eigvalsh(p0).min() > 0.0
    assert max(np.linalg.eigvalsh(a.T @ p0 @ a - p0).max() for a in mats) < 0.0
    assert_decreases(mats, lambda c: p0, np.zeros((1, 0)), r.rate)
    # a common P_0 covers every convex combination of the matrices
    w = np.random.default_rng(0).dirichlet(np.ones(3), size=200)
    assert check_lyapunov(np.einsum("kj,jab->kab", w, mats), p0).rate <= r.rate + 1e-12


def test_stable_matrices_without_common_lyapunov_function_are_refused():
    # each has ρ = 0.45, but alternating them grows 4-fold every two steps
    a1, a2 = np.array([[0.0, 2.0], [0.1, 0.0]]), np.array([[0.0, 0.1], [2.0, 0.0]])
    assert np.abs(np.linalg.eigvals([a1, a2])).max() < 0.5
    assert np.abs(np.linalg.eigvals(a1 @ a2)).max() == pytest.approx(4.0)
    r = lyapunov_lmi(np.stack([a1, a2]))
    assert not r.certified and r.p is None and r.status == "infeasible"


def test_an_unstable_matrix_is_refused_without_a_solve():
    r = lyapunov_lmi(np.stack([np.diag([0.5, 0.6]), np.array([[1.01, 0.0], [0.3, 0.2]])]))
    assert not r.certified and r.solves == 0 and r.max_spectral_radius == pytest.approx(1.01)


def test_the_numpy_check_decides_not_the_solver(monkeypatch):
    a = np.array([[[0.5, 10.0], [0.0, 0.5]]])  # ρ = 0.5, but ||A|| = 10
    assert not check_lyapunov(a, np.eye(2)).proves(0.999)
    assert check_lyapunov(a, -np.eye(2)).p_min_eig < 0.0
    good = lyapunov_lmi(a)
    assert good.certified and check_lyapunov(a, good.p).proves(good.rate)
    # a solver that claims "optimal" certifies nothing unless numpy agrees: a P that is not
    # positive definite, and one that weights x_1, which x_2 drives 10-fold, so V grows
    for fake in (-np.eye(2), np.diag([1e6, 1.0])):
        monkeypatch.setattr(
            lmi._Lmi, "solve", lambda self, gamma, p=fake: ("FAKE", "optimal", p[None])
        )
        lying = lyapunov_lmi(a)
        assert not lying.certified and lying.solver == "FAKE" and lying.rate > 1.0


def test_parameter_dependent_lyapunov_function_where_no_common_one_exists():
    # two stable matrices (ρ 0.90, 0.77) with no common P_0, but a P(θ) per vertex θ = ±1
    # proves arbitrary switching at the rate of the slower one
    mats = np.array([[[0.338, 0.121], [-0.793, -0.974]], [[0.673, -0.603], [-0.074, 0.327]]])
    theta = np.array([[-1.0], [1.0]])
    assert lyapunov_lmi(mats).status == "infeasible"
    r = lyapunov_lmi(mats, theta)
    assert r.certified and r.p.shape == (2, 2, 2) and r.lmis == 4
    assert r.rate == pytest.approx(r.max_spectral_radius, abs=2e-3)
    p = r.p
    assert_decreases(mats, lambda c: p[0] + c[0] * p[1], theta, r.rate, theta)


# --------------------------------------------------------------------------- the shipped rig


@pytest.fixture(scope="module")
def shipped(paper):
    return certify(paper.model, paper.controller, paper.t_s_s)


def test_shipped_configuration_is_certified(shipped):
    assert shipped.certified
    for loop in (shipped.controller, shipped.observer):
        assert loop.certified and loop.rate <= 1.0 - shipped.min_margin
        # no Lyapunov function can beat the spectral radius; the sample stays within it
        assert loop.max_spectral_radius_grid <= loop.rate
        assert loop.max_spectral_radius_sample <= loop.rate and loop.sample_rate <= loop.rate
    assert shipped.controller.grid_points == 5 * 5 * 9  # ±α_P give equal f: merged
    assert shipped.observer.grid_points == 4 * 3 * 7 * 5


def test_shipped_full_loop_is_within_the_bound_nominal_and_mismatched(shipped):
    """Issue 11's target: ρ <= 0.97 at every trim of the grid, for the nominal plant, each
    parameter alone at ±25 %, the issue's four together and all together at ±25 %, and the
    box corners that scripts/mismatch_corners.py found worst, one of them unstable (ρ 1.118)
    with the laws on the observer's prediction."""
    m = shipped.full_loop
    assert m.certified and shipped.design_model_certified
    names = {c.case.name for c in m.cases}
    for group in PARAMETER_GROUPS:
        assert {f"{group} -25%", f"{group} +25%"} <= names
    issue = ", ".join(ISSUE_GROUPS)
    assert {"nominal", f"{issue} -25%", f"{issue} +25%", "all -25%", "all +25%"} <= names
    assert set(BOX_CORNERS) <= names
    for c in m.cases:
        assert len(c.points) == np.prod(NODES)
        assert c.rho_controlled.max() <= RHO_MAX, c.case.name
        assert c.residual.max() <= 1e-8
        # the grid reaches the corners: α_M,d from ε_M to 1, ω_P over the envelope, τ from 0
        assert c.points[:, 0].min() == shipped.operating_range.alpha_m[0]
        assert c.points[:, 0].max() == 1.0
        assert tuple(c.points[:, 1][[0, -1]]) == shipped.operating_range.omega_p_rad_per_s
        assert c.points[:, 2].min() == 0.0
        # what is above the bound is the load's own mode, never a controlled one
        above = c.rho > RHO_MAX
        lam = c.load_eigenvalue[above]
        assert np.isfinite(lam).all()
        if c.case.name in BOX_CORNERS:
            # the held torque drifts with the speed along the mode by up to 10 % of the
            # load's damping (test_full_loop's load-mode test), and moves its rate as much
            assert (np.abs(c.rho[above] - lam) <= 0.1 * (1.0 - lam)).all()
        else:
            assert np.allclose(c.rho[above], lam, atol=0.05 * (1 - RHO_MAX))


def test_the_euler_observer_passes_the_lmis_but_not_the_full_loop(paper, monkeypatch):
    """Issue 11: with eq. (38) by Euler on every row and the laws on its prediction, the
    design-model LMIs certify (each half alone, true states), while the loop they form
    oscillates at α_M = 1, top ω_P."""
    printed_observer(monkeypatch, verify_module, full_loop_module)
    cert = certify(paper.model, paper.controller, paper.t_s_s, observer_nodes=(3, 2, 3, 2),
                   samples=50, full_loop_nodes=(2, 2, 2), mismatches=MISMATCHES[:1])  # fmt: skip
    assert cert.design_model_certified and not cert.certified
    c = cert.full_loop.cases[0]
    assert c.rho_controlled.max() > 1.0
    alpha_m, omega_p, _ = c.points[c.worst]
    assert (alpha_m, omega_p) == (1.0, paper.model.omega_p_max_rad_per_s)
    mode = c.dominant[c.worst]
    assert 5.0 <= abs(np.angle(mode)) / (2 * np.pi * paper.t_s_s) <= 6.5
    assert "NOT CERTIFIED: full loop at its trims NO, design-model LMIs yes" in summary(cert)


def test_shipped_lyapunov_functions_hold_in_plain_numpy(paper, shipped):
    box = operating_range(paper.model).box()
    args = (paper.model, paper.controller, paper.t_s_s)
    for loop, matrices, nodes in (
        (shipped.controller, closed_loop_matrices, CONTROLLER_NODES),
        (shipped.observer, observer_error_matrices, OBSERVER_NODES),
    ):
        a, theta = matrices(grid_points(box, nodes), *args)
        lo, hi = loop.theta_bounds.T
        result = loop.common if loop.common.certified else loop.parameter_dependent
        p = result.p
        q = p.shape[0] - 1
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=q))).reshape(2**q, q)
        theta_n = None if q == 0 else (theta - (lo + hi) / 2) / ((hi - lo) / 2)
        assert_decreases(a, lambda c, p=p: p[0] + np.einsum("j,jab->ab", c, p[1:]), corners,
                         result.rate, theta_n)  # fmt: skip
        assert result.rate <= loop.rate <= 1.0 - shipped.min_margin


def test_paper_vertices_sit_at_the_corners_of_the_sdc_bounds(paper, shipped):
    box = operating_range(paper.model).box()
    args = (paper.model, paper.controller, paper.t_s_s)
    for loop, matrices, nodes, vertices in (
        (shipped.controller, closed_loop_matrices, CONTROLLER_NODES, controller_vertices),
        (shipped.observer, observer_error_matrices, OBSERVER_NODES,
         lambda pts, th: observer_vertices(pts, th, paper.model)),
    ):  # fmt: skip
        pts = grid_points(box, nodes)
        _, theta = matrices(pts, *args)
        _, theta_v = matrices(vertices(pts, theta), *args)
        corners = np.array(list(itertools.product(*loop.theta_bounds)))
        np.testing.assert_allclose(theta_v, corners, rtol=1e-12, atol=1e-30)


def test_certified_rate_bounds_switching_between_extreme_operating_points(paper, shipped):
    # any product of loop matrices grows at most like γ^k; the worst periodic switching
    # between the controller's vertices found by search is 0.952
    a_v = vertex_loops(paper, paper.controller)
    worst = max(
        np.abs(np.linalg.eigvals(np.linalg.matrix_power(a_v[j], m) @ np.linalg.matrix_power(a_v[i], k))).max() ** (1 / (k + m))
        for i, j in itertools.permutations(range(4), 2)
        for k in range(1, 7)
        for m in range(1, 7)
    )  # fmt: skip
    assert 0.9 < worst <= shipped.controller.rate


# --------------------------------------------------------------------------- refused weights


def test_weights_unstable_under_switching_are_not_certified(paper):
    # ten times the feedback input excursion (R/100): every frozen loop is stable
    # (ρ <= 0.75), but alternating two operating points grows the state every step
    weights = dataclasses.replace(paper.controller, dev_u_fb_v=10.0)
    cert = certify(paper.model, weights, paper.t_s_s, observer_nodes=(3, 2, 3, 2), samples=50,
                   full_loop_nodes=None)  # fmt: skip
    c = cert.controller
    assert not cert.certified and not c.certified and c.method == "none"
    assert "full loop: not analysed" in summary(cert)
    assert c.max_spectral_radius_grid < 0.8
    assert c.common.status == "infeasible" and c.parameter_dependent.status == "infeasible"
    a_v = vertex_loops(paper, weights)
    # vertices are (f_min, f_c,min), (f_min, f_c,max), (f_max, f_c,min), (f_max, f_c,max)
    assert np.abs(np.linalg.eigvals(a_v[1] @ a_v[2])).max() > 1.2  # no Lyapunov function exists


def test_a_gate_stops_at_the_first_refuted_check(paper):
    """until_refuted (rigctl run's gate) skips the full loop once an LMI has failed: the
    same verdict without the bulk of the time. Without it the full loop is analysed."""
    weights = dataclasses.replace(paper.controller, dev_u_fb_v=10.0)
    quick = dict(observer_nodes=(3, 2, 3, 2), samples=50, full_loop_nodes=(2, 2, 2),
                 mismatches=full_loop_module.MISMATCHES[:1])  # fmt: skip
    gate = certify(paper.model, weights, paper.t_s_s, until_refuted=True, **quick)
    assert not gate.certified and not gate.controller.certified and gate.full_loop is None
    full = certify(paper.model, weights, paper.t_s_s, **quick)
    assert not full.certified and full.full_loop is not None


# --------------------------------------------------------------------------- command line


def test_verify_exit_code_1_when_not_certified(tmp_path, capsys):
    text = (CONFIG_DIR / "controller.toml").read_text()
    assert "dev_u_fb_v = 1.0\n" in text
    controller = tmp_path / "controller.toml"
    controller.write_text(text.replace("dev_u_fb_v = 1.0\n", "dev_u_fb_v = 10.0\n"))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["verify", "--weights", str(controller), "--samples", "50",
                              "--full-loop-nodes", "2", "2", "2"])  # fmt: skip
    assert args.func(args) == 1
    assert "NOT CERTIFIED" in capsys.readouterr().out


def rigctl(*args):
    return subprocess.run(
        [sys.executable, "-m", "rigctl.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_rigctl_verify_writes_report_and_figures(tmp_path):
    out = rigctl("verify", "--scenario", str(SCENARIOS / "paper.toml"), "--samples", "200",
                 "--full-loop-nodes", "2", "3", "2",
                 "--report", str(tmp_path / "r.json"), "--plot", str(tmp_path / "plots"))  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "CERTIFIED: full loop at its trims yes, design-model LMIs yes" in out.stdout
    assert "worst trims:" in out.stdout and "the load's own mode" in out.stdout
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["certified"] is True and rep["design_model_certified"] is True
    assert {"controller", "observer", "full_loop", "operating_range", "covered",
            "not_covered"} <= rep.keys()  # fmt: skip
    full = rep["full_loop"]
    assert full["certified"] is True and full["worst_rho_controlled"] <= full["rho_max"] == RHO_MAX
    assert full["nodes"] == {"alpha_m_ref": 2, "omega_p_rad_per_s": 3, "tau_ref_nm": 2}
    assert full["plants"] == len(MISMATCHES) == len(full["cases"])
    assert full["trims"] == 12 * len(MISMATCHES)
    worst = full["worst_points"]
    assert worst[0]["rho_controlled"] == full["worst_rho_controlled"]
    assert [w["rho_controlled"] for w in worst] == sorted((w["rho_controlled"] for w in worst),
                                                         reverse=True)  # fmt: skip
    for case in full["cases"]:
        assert len(case["points"]) == len(case["rho_controlled"]) == 12
        assert case["max_rho_controlled"] == max(case["rho_controlled"])
    for loop in ("controller", "observer"):
        assert {"certified", "method", "rate_per_step", "margin", "max_spectral_radius_grid",
                "max_spectral_radius_sample", "sample_rate_per_step", "common_p0",
                "parameter_dependent", "paper_vertices"} <= rep[loop].keys()  # fmt: skip
        assert rep[loop]["rate_per_step"] < 1.0
    for png in ("fig04_closed_loop_eigenvalues.png", "fig05_observer_error_eigenvalues.png",
                "fig_full_loop_spectral_radius.png", "fig_full_loop_eigenvalues.png"):  # fmt: skip
        assert (tmp_path / "plots" / png).stat().st_size > 10_000


def test_rigctl_verify_config_error_is_exit_code_2():
    out = rigctl("verify", "--alpha-p-range", "0.5", "-0.5")
    assert out.returncode == 2
    assert "alpha_p range" in out.stderr and "Traceback" not in out.stderr
    out = rigctl("verify", "--full-loop-nodes", "1", "4", "4")
    assert out.returncode == 2
    assert "--full-loop-nodes" in out.stderr and "Traceback" not in out.stderr
