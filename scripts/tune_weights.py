"""The sweep behind configs/controller.toml's [feedback]/[observer] weights: reproducible.

Each candidate (a few weights around the shipped ones, the rest as shipped) is scored on
every envelope scenario and on the deterministic grid of steps and S-ramps of
tests/test_envelope.py, against the issue's numbers:

    settled RMS ≤ 1 % of the range, step overshoot ≤ 10 %, 2 % settling ≤ 1 s on the
    nominal plant, S-ramps within 1 N·m, no growing oscillation,

and the full loop's spectral radius (rigctl.analysis.full_loop) over the 25 plants of
`rigctl verify` (with the ±25 % box's worst corners) and the two plants of the
mismatch25_* scenarios, which move C_H, J_V, d_V, leakage, friction and the servo lags
together. The rule: the numbers are constraints, the robustness is the objective. Of the
candidates inside every number by --min-margin (15 %) or more, the one with the smallest
full-loop ρ (at most 0.97); the paper scenario's RMS (≤ 0.128 N·m) is printed beside it.

    .venv/bin/python scripts/tune_weights.py --noise-floor-sigmas 4   # ~8 min, 2 jobs
    .venv/bin/python scripts/tune_weights.py --quick    # ω_P = 100 rad/s grid only

The shipped weights are the choice with the settling band's floor at 4 σ of the Δp sensor
noise (rigctl/sim.py's is 4.5), not 3: at α_M = 1 the loop's torque jitter (the 3-tick mean
of the true torque on a held 30 N·m at ω_P 100-190 rad/s, seed 3, 20 s, no step) has
σ 0.084-0.090 N·m = 0.94-1.01 σ_Δp f_c and reaches 0.25-0.27 N·m = 2.8-3.0 σ, so a 3 σ
band (0.267 N·m) is left by noise alone, and with it a candidate passes or fails the 1 s
settling by where one noise spike falls (with the laws still on the prediction x̂(k),
seed 3: 4.3 s, 1.25 s after a step that was in its band at 0.55 s).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import multiprocessing
from pathlib import Path

import rigctl.sim
from rigctl.analysis.full_loop import MISMATCHES, RHO_MAX, Mismatch, full_loop_map
from rigctl.params import ControllerParams, Reference, Scenario, load_scenario
from rigctl.sim import report, simulate, step_responses, torque_holdable

SCENARIOS = Path(__file__).resolve().parent.parent / "configs" / "scenarios"
NOMINAL = ("steps", "ramps", "corner_low", "corner_high", "saturation")
MISMATCH = ("mismatch25_high", "mismatch25_low")
SETTLE_LIMITED = ("steps", "corner_low")
# the candidates: each axis around its shipped value
AXES = {
    "dev_w_nm_s": (1.5, 2.0, 3.0),
    "sigma_dp_pa": (1.0e5, 2.0e5),
    "sigma_q_u_m3_per_s": (1.0e-6, 2.0e-6),
    "ref_time_constant_s": (0.1, 0.12, 0.15),
}
GRID = list(itertools.product((0.3, 0.5, 0.75, 1.0), (100.0, 145.0, 190.0)))
STEPS = ((5, 10), (10, 5), (10, 25), (25, 10), (5, 45), (45, 5), (20, 40), (40, 20))
RAMPS = ((10, 45), (45, 10), (20, 30))


def with_weights(sc: Scenario, weights: dict[str, float]) -> Scenario:
    return dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, **weights))


def margins(weights: dict[str, float], omega_ps: tuple[float, ...]) -> dict[str, float]:
    """1 - value/limit of every number (negative: missed), the worst per kind."""
    m: dict[str, float] = {}

    def worst(key: str, value: float) -> None:
        m[key] = min(m.get(key, math.inf), value)

    for name in NOMINAL + MISMATCH:
        rep = report(simulate(with_weights(load_scenario(SCENARIOS / f"{name}.toml"), weights)))
        if name != "saturation":
            worst("settled_rms", 1.0 - rep["torque_rms_error_settled_percent_of_range"] / 1.0)
        tail, settled = (
            rep["torque_error_highpass_rms_tail_nm"],
            rep["torque_error_highpass_rms_settled_nm"],
        )
        worst("oscillation", 1.0 - tail / (1.5 * settled + 1e-3))
        worst("oscillation", 1.0 - tail / (0.01 * rep["torque_range_nm"]))
        if rep["steps"]:
            worst("overshoot", 1.0 - rep["step_overshoot_max_percent"] / 10.0)
        if name in SETTLE_LIMITED:
            worst("settling", 1.0 - rep["step_settling_max_s"] / 1.0)
        if name == "ramps":
            worst("ramp", 1.0 - rep["torque_max_error_settled_nm"] / 1.0)
        if name == "saturation":
            (step,) = rep["step_responses"]
            worst("recovery", 1.0 - step["settling_s"] / 1.0)
    paper = with_weights(load_scenario(SCENARIOS / "paper.toml"), weights)
    for (am, wp), (a, b) in itertools.product(GRID, STEPS + RAMPS):
        if wp not in omega_ps or not torque_holdable(paper.model, max(a, b), am, wp):
            continue
        ramp = (a, b) in RAMPS
        tau = Reference((0.0, 3.0, 4.0 if ramp else 3.001), (a, a, b))
        sc = dataclasses.replace(
            paper, name="grid", duration_s=tau.t_s[-1] + 2.5, seed=3, tau_m_ref_nm=tau,
            alpha_m_ref=Reference.constant(am), omega_p_rad_per_s=Reference.constant(wp),
        )  # fmt: skip
        r = simulate(sc)
        if ramp:
            worst("ramp", 1.0 - report(r)["torque_max_error_settled_nm"] / 1.0)
        else:
            (s,) = step_responses(r)
            worst("overshoot", 1.0 - s.overshoot_percent / 10.0)
            worst("settling", 1.0 - (s.settling_s if s.settled else math.inf) / 1.0)
    m["paper_rms"] = 1.0 - report(simulate(paper))["torque_rms_error_nm"] / 0.128
    return m


def scenario_mismatch(name: str) -> Mismatch:
    """The plant of an envelope scenario as a Mismatch of the full-loop map. The scenarios
    move C_H, J_V, d_V, leakage, friction and the servo lags together, without the servo
    gains: a combination the plants of `rigctl verify` do not hold."""
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    factors = tuple(
        (f.name, getattr(sc.plant, f.name) / getattr(sc.model, f.name))
        for f in dataclasses.fields(sc.model)
        if isinstance(getattr(sc.model, f.name), float)
        and getattr(sc.model, f.name) != 0.0
        and getattr(sc.plant, f.name) != getattr(sc.model, f.name)
    )
    return Mismatch(name, factors)


def score(
    weights: dict[str, float], omega_ps: tuple[float, ...], floor_sigmas: float
) -> tuple[float, dict, dict]:
    rigctl.sim.NOISE_FLOOR_SIGMAS = floor_sigmas  # in this worker's rigctl.sim
    m = margins(weights, omega_ps)
    return min(m.values()), weights, m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the grid at ω_P = 100 rad/s only")
    ap.add_argument(
        "--min-margin", type=float, default=0.15,
        help="full-loop maps for the candidates this far (a fraction) inside every number",
    )  # fmt: skip
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument(
        "--noise-floor-sigmas", type=float, default=rigctl.sim.NOISE_FLOOR_SIGMAS,
        help="the settling band's floor in σ of the Δp sensor (rigctl/sim.py; see below)",
    )  # fmt: skip
    args = ap.parse_args()
    omega_ps = (100.0,) if args.quick else (100.0, 145.0, 190.0)
    candidates = [dict(zip(AXES, v, strict=True)) for v in itertools.product(*AXES.values())]
    with multiprocessing.Pool(args.jobs) as pool:
        jobs = [(w, omega_ps, args.noise_floor_sigmas) for w in candidates]
        rows = pool.starmap(score, jobs)
    for worst, weights, m in rows:
        text = " ".join(f"{k}={v:+.3f}" for k, v in m.items())
        print(f"{worst:+.3f} {weights} {text}")
    paper = load_scenario(SCENARIOS / "paper.toml")
    kept = [row for row in rows if row[0] >= args.min_margin]
    with multiprocessing.Pool(args.jobs) as pool:
        rhos = pool.map(loop_rho, [with_weights(paper, w).controller for _, w, _ in kept])
    print(f"\nwithin every number by {args.min_margin:.0%} or more; the full loop's worst")
    print("controlled-mode ρ over the 25 plants of `rigctl verify` and the mismatch25_* plants:")
    for (worst, weights, m), (verify, scen) in zip(kept, rhos, strict=True):
        rms = 0.128 * (1.0 - m["paper_rms"])
        print(f"{worst:+.3f} {weights} rho_verify={verify:.4f} rho_scenarios={scen:.4f} "
              f"paper_rms={rms:.4f}")  # fmt: skip
    best = min(range(len(kept)), key=lambda i: max(rhos[i]), default=None)
    chosen = None if best is None or max(rhos[best]) > RHO_MAX else kept[best][1]
    print(f"\nchosen (the smallest full-loop ρ, at most {RHO_MAX}): {chosen}")


def loop_rho(weights: ControllerParams) -> tuple[float, float]:
    paper = load_scenario(SCENARIOS / "paper.toml")
    cases = (*MISMATCHES, *(scenario_mismatch(n) for n in MISMATCH))
    loop = full_loop_map(paper.model, weights, paper.t_s_s, cases=cases)
    rho = [float(c.rho_controlled.max()) for c in loop.cases]
    return max(rho[: len(MISMATCHES)]), max(rho[len(MISMATCHES) :])


if __name__ == "__main__":
    main()
