"""``rigctl bench``: the runtime's speed and footprint, side by side in one run.

    rigctl bench [--lateness-s 60] [--floor-s 60] [--rate-s 60] [--rates 20,100,250,500,1000]
                 [--skip STEP,...] [--json F]

Measured, in this order, on this machine (described in the output):

- compute: the warm-started Riccati solves of eq. (23) and (41) against scipy's
  ``solve_discrete_are`` and ``control.dlqr`` on the matrices of a paper-scenario run
  (ratios and residuals), and ``control_tick`` (the whole tick's laws) p50/p99/max,
  one tick after the other and once per period as the real-time loop runs it,
  beside plain Python of the tick's p50 timed alike (what the machine adds to any
  computation that long);
- sim: ``rigctl sim`` of the paper scenario, in multiples of real time;
- campaign: ``rigctl campaign`` of every controller on 200 draws of it on one Dask worker,
  in simulated seconds per wall second (per core), and 8 of them run by run, for the
  ratio of the batched runs (rigctl.sim.simulate_batch) over the one-by-one;
- lockstep: the virtual rig and the controller as two processes on the default bus;
- floor: the same wake-up schedule in an empty loop, and the time the hypervisor took the
  controller's CPU away (steal): the best lateness this machine allows;
- lateness: 20 Hz real time with telemetry on (MCAP recording, Rerun traces) for
  ``--lateness-s``, the other core idle, then loaded by a busy process the bench starts
  and stops; the controller's wake-up lateness, deadline misses and peak resident memory;
- rates: the highest loop rate of ``--rates`` that runs ``--rate-s`` with 0 misses and exit
  0, the other core idle; rates_loaded: the same with it loaded. A period shorter than the
  shipped profile's 10 ms sensor cycle runs on configs/profiles/hst_e2e_1ms.toml (the same
  frames, sensors every 1 ms), both processes speaking it.

Each process run is the user's: ``virtual-rig`` and ``rigctl run`` on the embedded default
bus (vcan0, else UDP multicast in a private network namespace, which needs root). The
controller is pinned to the first CPU, the busy process to the last.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from drivers.profile import DEFAULT_PROFILE
from rigctl import preflight
from rigctl.errors import writing
from rigctl.runtime.signals import die_with_parent

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
PAPER = CONFIGS / "scenarios" / "paper.toml"
FAST_PROFILE = CONFIGS / "profiles" / "hst_e2e_1ms.toml"
# the rate runs' shortest stale window (configs/scenarios/paper_1khz.toml's): at 1 kHz
# the shipped 2 ticks would be 2 ms, less than this VM holds a process now and then (7 ms)
RATE_BLIND_S = 0.01
CONTROLLER_CPU = 0


@contextlib.contextmanager
def busy_core(enabled: bool = True) -> Iterator[None]:
    """A process spinning on the machine's last CPU for as long as the block runs, at the
    normal policy whatever the caller's (a real-time caller's child would starve it)."""
    if not enabled:
        yield
        return
    cpu = (os.cpu_count() or 1) - 1
    code = (f"import os; os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)); "
            f"os.sched_setaffinity(0, {{{cpu}}})\nwhile True: pass")  # fmt: skip
    spin = subprocess.Popen([sys.executable, "-c", code], preexec_fn=die_with_parent)
    try:
        yield
    finally:
        spin.kill()
        spin.wait()


def machine() -> dict[str, object]:
    """What the figures were measured on."""
    model = next((line.partition(":")[2].strip() for line in
                  Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())  # fmt: skip
    return {"cpu": model, "cpus": os.cpu_count(), "kernel": platform.release(),
            "python": platform.python_version(), "load_1min": os.getloadavg()[0]}  # fmt: skip


def scenario_file(
    directory: Path, name: str, duration_s: float, t_s_s: float, stale_ticks: int | None = None
) -> Path:
    """The paper scenario with another duration and period (and stale window, if given)."""
    path = directory / f"{name}.toml"
    safety = "" if stale_ticks is None else f"[safety]\nstale_ticks = {stale_ticks}\n"
    path.write_text(
        f'[scenario]\nbase = "{PAPER}"\nname = "{name}"\nduration_s = {duration_s}\n'
        f't_s_s = {t_s_s}\nrig = "{CONFIGS}/rig.toml"\ncontroller = "{CONFIGS}/controller.toml"\n'
        + safety
    )
    return path


def steal_s(cpu: int = CONTROLLER_CPU) -> float:
    """The time [s] the hypervisor has taken CPU ``cpu`` away since boot (/proc/stat)."""
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith(f"cpu{cpu} "):
            return int(line.split()[8]) / os.sysconf("SC_CLK_TCK")
    return float("nan")


def floor_loop(duration_s: float, period_s: float, spin_s: float) -> dict[str, float]:
    """The wake-up lateness of an empty loop scheduled as the controller's is (SCHED_FIFO,
    its CPU, absolute deadlines, sleep then spin): what the machine allows at best. Its
    deadline misses are the wake-ups later than the next deadline."""
    from rigctl.runtime.loop import realtime_setup

    realtime_setup(CONTROLLER_CPU)  # the loop's own set-up: its CPU, SCHED_FIFO, locking
    late = []
    t0 = time.monotonic() + period_s
    for k in range(round(duration_s / period_s)):
        deadline = t0 + k * period_s
        if (nap := deadline - spin_s - time.monotonic()) > 0.0:
            time.sleep(nap)
        while (now := time.monotonic()) < deadline:
            pass
        late.append(now - deadline)
    late.sort()
    return {"lateness_p50_ms": 1e3 * late[len(late) // 2],
            "lateness_p99_ms": 1e3 * late[int(0.99 * len(late))],
            "lateness_max_ms": 1e3 * late[-1], "ticks": len(late),
            "deadline_misses": sum(x > period_s for x in late)}  # fmt: skip


def bench_floor(duration_s: float, loaded: bool, rates_hz: list[float]) -> dict[str, dict]:
    """:func:`floor_loop` in a process of its own at 20 Hz and at the fastest of
    ``rates_hz``, spinning as ``rigctl run`` does (spin_time_s), and the steal
    time meanwhile; keyed by the rate."""
    from rigctl.runtime.loop import spin_time_s

    runs = {}
    for rate in sorted({20.0, max(rates_hz)}):
        period_s = 1.0 / rate
        spin_s = spin_time_s(period_s)
        code = (f"import json; from rigctl.bench import floor_loop; "
                f"print(json.dumps(floor_loop({duration_s}, {period_s}, {spin_s})))")  # fmt: skip
        stolen = steal_s()
        with busy_core(loaded):
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True)  # fmt: skip
        runs[f"{rate:g}"] = json.loads(out.stdout) | {"steal_s": steal_s() - stolen}
    return runs


def run_pair(
    scenario: Path, out: Path, *, lockstep: bool, record: bool = False, profile: Path | None = None
) -> dict:
    """``virtual-rig`` and ``rigctl run`` on the default bus, both on ``profile`` if given;
    the controller's report (``exit_code`` added, and ``wall_s``: the controller process from
    start to exit)."""
    mode = ["--lockstep"] if lockstep else []
    mode += ["--profile", str(profile)] if profile is not None else []
    py = sys.executable
    rig = subprocess.Popen([py, "-m", "virtual_rig.cli", "--scenario", str(scenario), *mode],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           preexec_fn=die_with_parent)  # fmt: skip
    report = out / f"{scenario.stem}.json"
    # the demo's telemetry: the MCAP recording and the Rerun traces (to a file)
    telemetry = ["--record", str(out / f"{scenario.stem}.mcap"),
                 "--rerun", f"save:{out / scenario.stem}.rrd"] if record else []  # fmt: skip
    argv = [py, "-m", "rigctl.cli", "run", "--scenario", str(scenario), "--report", str(report),
            "--rig-timeout", "60", "--cpu", str(CONTROLLER_CPU), *mode, *telemetry]  # fmt: skip
    start = time.monotonic()
    try:
        ctl = subprocess.run(argv, capture_output=True, text=True, preexec_fn=die_with_parent)
    finally:
        rig.terminate()
        rig.wait(timeout=30)
    wall_s = time.monotonic() - start
    if not report.exists():
        raise RuntimeError(f"rigctl run wrote no report (exit {ctl.returncode}): {ctl.stderr}")
    return json.loads(report.read_text()) | {"exit_code": ctl.returncode, "wall_s": wall_s}


SIM_RUNS = 5  # single runs of the paper scenario, each timed: the machine's speed moves 2x


def bench_sim(runs: int = SIM_RUNS) -> dict[str, Any]:
    """``runs`` single runs of the paper scenario one after the other, each a whole
    ``simulate`` timed from its call: their median (``x_real_time``), fastest and slowest
    (this machine's speed moves by up to 2x within seconds, so one run says little)."""
    from rigctl.params import load_scenario
    from rigctl.sim import simulate

    sc = load_scenario(PAPER)
    walls = []
    for _ in range(runs):
        start = time.perf_counter()
        simulate(sc)
        walls.append(time.perf_counter() - start)
    wall_s = statistics.median(walls)
    return {
        "scenario_s": sc.duration_s,
        "runs": runs,
        "wall_s": wall_s,
        "walls_s": walls,
        "x_real_time": sc.duration_s / wall_s,
        "x_real_time_range": [sc.duration_s / max(walls), sc.duration_s / min(walls)],
    }


CAMPAIGN_SAMPLES = 200  # draws: 800 runs of the paper scenario's 80 s, 64 000 simulated s
ONE_BY_ONE_SAMPLES = 8  # the same runs one by one, for the ratio: 32 runs, 2 560 s


def bench_campaign(
    scenario: Path = PAPER, samples: int = CAMPAIGN_SAMPLES, one_by_one: int = ONE_BY_ONE_SAMPLES
) -> dict:
    """``rigctl campaign`` of every controller on ``samples`` draws of ``scenario`` on one
    Dask worker (one core), timed from the submission of the runs to the last result, the
    cluster started and warmed up first (rigctl.campaign.warm_worker); then the first
    ``one_by_one`` draws run by run (``batch=1``, every run its own simulate), for the
    ratio. Without Dask, the reason."""
    from rigctl.campaign import (
        CampaignError,
        dask_client,
        load_uncertainty,
        simulated_s,
        timed_campaign,
    )
    from rigctl.control.registry import CONTROLLERS
    from rigctl.params import load_scenario

    names = list(CONTROLLERS)
    sc = load_scenario(scenario)
    out = {}
    try:
        with dask_client(1) as client:
            for key, draws, batch in (("batched", samples, None), ("one_by_one", one_by_one, 1)):
                rows, wall_s = timed_campaign(client, scenario, names, draws, 0,
                                              load_uncertainty(), batch=batch)  # fmt: skip
                sim_s = simulated_s([sc], names, draws)
                out[key] = {"runs": len(rows), "failed": sum(r["status"] != "ok" for r in rows),
                            "simulated_s": sim_s, "wall_s": wall_s,
                            "simulated_s_per_wall_s_per_core": sim_s / wall_s}  # fmt: skip
    except CampaignError as exc:
        return {"error": str(exc)}
    ratio = (out["batched"]["simulated_s_per_wall_s_per_core"]
             / out["one_by_one"]["simulated_s_per_wall_s_per_core"])  # fmt: skip
    return {"workers": 1, **out["batched"], "one_by_one": out["one_by_one"],
            "batched_over_one_by_one": ratio}  # fmt: skip


def bench_lockstep(tmp: Path) -> dict[str, float]:
    from rigctl.params import load_scenario

    rep = run_pair(PAPER, tmp, lockstep=True)
    duration_s = load_scenario(PAPER).duration_s
    loop_s = rep["scheduler"]["loop_wall_s"]
    return {"exit_code": rep["exit_code"], "scenario_s": duration_s, "loop_wall_s": loop_s,
            "x_real_time": duration_s / loop_s, "process_wall_s": rep["wall_s"],
            "x_real_time_with_start": duration_s / rep["wall_s"]}  # fmt: skip


def bench_lateness(tmp: Path, duration_s: float, loaded: bool) -> dict:
    name = "lateness_loaded" if loaded else "lateness_idle"
    stolen = steal_s()
    with busy_core(loaded):
        rep = run_pair(scenario_file(tmp, name, duration_s, 0.05), tmp, lockstep=False,
                       record=True)  # fmt: skip
    return {"exit_code": rep["exit_code"], "frame_errors": rep["frame_errors"],
            "steal_s": steal_s() - stolen} | rep["scheduler"]  # fmt: skip


def rate_settings(period_s: float) -> tuple[Path | None, int]:
    """The profile (None: the shipped one) and stale_ticks of a rate run: FAST_PROFILE for
    a period below the shipped sensors' cycle; a sensor may be silent for RATE_BLIND_S
    before it is lost, and for at least the shipped stale_ticks."""
    from drivers.profile import shipped_profile
    from rigctl.params import load_scenario

    profile = FAST_PROFILE if period_s < shipped_profile().slowest_sensor.cycle_s else None
    shipped_stale_ticks = load_scenario(PAPER).safety.stale_ticks
    return profile, max(shipped_stale_ticks, math.ceil(RATE_BLIND_S / period_s - 1e-9))


def bench_rates(tmp: Path, rates_hz: list[float], duration_s: float, loaded: bool) -> dict:
    """Each rate in turn, the other core ``loaded`` or idle; the highest with 0 misses and
    exit 0, on :func:`rate_settings`."""
    runs = {}
    with busy_core(loaded):
        for rate in sorted(rates_hz):
            period_s = 1.0 / rate
            profile, stale = rate_settings(period_s)
            path = scenario_file(tmp, f"rate_{rate:g}hz", duration_s, period_s, stale)
            stolen = steal_s()
            rep = run_pair(path, tmp, lockstep=False, profile=profile)
            name = (profile or DEFAULT_PROFILE).name
            head = {"exit_code": rep["exit_code"], "profile": name, "steal_s": steal_s() - stolen,
                    "frame_errors": rep["frame_errors"]}  # fmt: skip
            runs[f"{rate:g}"] = head | rep["scheduler"]
    held = [float(r) for r, v in runs.items() if v["exit_code"] == 0 and not v["deadline_misses"]]
    return {"runs": runs, "highest_hz_without_misses": max(held, default=None)}


def compute_figures() -> dict:
    """Scheduled as the loop is (its CPU, SCHED_FIFO where permitted), so what is measured
    is the computation, not the machine's other work."""
    from rigctl.analysis.compute_bench import bench_dare, bench_tick, dare_cases
    from rigctl.params import load_scenario
    from rigctl.runtime.loop import realtime_setup

    realtime_setup(CONTROLLER_CPU)  # the loop's own set-up: its CPU, SCHED_FIFO, locking
    sc = load_scenario(PAPER)
    return {"dare": bench_dare(dare_cases(sc), repeats=3), "tick": bench_tick(sc)}


def bench_compute() -> dict:
    """:func:`compute_figures` in a child with one BLAS thread: on a machine whose other
    core is busy, a multi-threaded OpenBLAS makes scipy's solver on these small matrices
    ten times slower (3.5 ms), which would flatter the ratio."""
    code = "import json; from rigctl import bench; print(json.dumps(bench.compute_figures()))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=os.environ | {"OPENBLAS_NUM_THREADS": "1"})  # fmt: skip
    return json.loads(out.stdout) | {"openblas_threads": 1}


def table(results: dict) -> str:
    """The figures that the README quotes, one per line, with the issue's goal."""
    rows: list[tuple[str, str, str]] = []
    compute = results.get("compute")
    if compute:
        for kind, d in compute["dare"].items():
            rows.append((f"DARE {kind}: ours / scipy / dlqr median µs",
                         f"{d['ours_median_us']:.1f} / {d['scipy_median_us']:.1f} / "
                         f"{d['dlqr_median_us']:.1f} (scipy {d['scipy_ratio']:.1f}x, "
                         f"residual {d['ours_residual_max']:.1e})", ">= 10x, <= 1e-9"))  # fmt: skip
        t = compute["tick"]
        rows.append(("control_tick p50 / p99 / max µs",
                     f"{t['p50_us']:.0f} / {t['p99_us']:.0f} / {t['max_us']:.0f}",
                     "p99 <= 250"))  # fmt: skip
        rows.append(("plain Python of the tick's p50 (the floor): p50 / p99 / max µs",
                     f"{t['floor_p50_us']:.0f} / {t['floor_p99_us']:.0f} / "
                     f"{t['floor_max_us']:.0f}", "the machine's floor"))  # fmt: skip
        rows.append((f"control_tick once per {t['per_period_s'] * 1e3:g} ms: p50 / p99 µs",
                     f"{t['per_period_p50_us']:.0f} / {t['per_period_p99_us']:.0f} "
                     f"({t['per_period_ticks']} ticks)",
                     "as the real-time loop runs it"))  # fmt: skip
    if "sim" in results:
        r = results["sim"]
        slowest, fastest = r["x_real_time_range"]
        rows.append(("rigctl sim, paper scenario", f"{r['x_real_time']:.0f}x real time (median of "
                     f"{r['runs']} runs, {slowest:.0f}-{fastest:.0f}x)", ">= 500x"))  # fmt: skip
    if "campaign" in results:
        r = results["campaign"]
        rows.append(("rigctl campaign on one worker: simulated s per wall s",
                     r["error"] if "error" in r else
                     f"{r['simulated_s_per_wall_s_per_core']:.0f} ({r['runs']} runs, "
                     f"{r['failed']} failed, {r['wall_s']:.1f} s); run by run "
                     f"{r['one_by_one']['simulated_s_per_wall_s_per_core']:.0f} "
                     f"({r['one_by_one']['runs']} runs): {r['batched_over_one_by_one']:.1f}x",
                     ">= 2000"))  # fmt: skip
    if "lockstep" in results:
        r = results["lockstep"]
        rows.append(("lockstep over the bus (the loop; the processes from their start)",
                     f"{r['x_real_time']:.1f}x / {r['x_real_time_with_start']:.1f}x real time",
                     ">= 40x"))  # fmt: skip
    for key, label in (("floor_idle", "other core idle"), ("floor_loaded", "other core busy")):
        for rate, r in results.get(key, {}).items():
            rows.append((f"empty loop at {rate} Hz: lateness p50 / p99 / max ms, {label}",
                         f"{r['lateness_p50_ms']:.3f} / {r['lateness_p99_ms']:.3f} / "
                         f"{r['lateness_max_ms']:.3f}, misses {r['deadline_misses']} of "
                         f"{r['ticks']}, steal {r['steal_s']:.2f} s",
                         "the machine's floor"))  # fmt: skip
    for key, label in (
        ("lateness_idle", "other core idle"),
        ("lateness_loaded", "other core busy"),
    ):
        if key in results:
            r = results[key]
            rows.append((f"20 Hz lateness p50 / p99 / max ms, {label}",
                         f"{r['lateness_p50_ms']:.3f} / {r['lateness_p99_ms']:.3f} / "
                         f"{r['lateness_max_ms']:.3f}, misses {r['deadline_misses']}, "
                         f"steal {r['steal_s']:.2f} s, exit {r['exit_code']}",
                         "p99 <= 0.1, max <= 1, 0 misses"))  # fmt: skip
            rows.append((f"controller peak RSS, {label}", f"{r['rss_max_mib']:.0f} MiB",
                         "<= 200"))  # fmt: skip
    for step, label in (("rates", "other core idle"), ("rates_loaded", "other core busy")):
        if step not in results:
            continue
        for rate, r in results[step]["runs"].items():
            rows.append((f"loop at {rate} Hz: misses, lateness p99 / max ms, {label}",
                         f"{r['deadline_misses']} of {r['ticks']}, {r['lateness_p99_ms']:.3f} / "
                         f"{r['lateness_max_ms']:.3f}, steal {r['steal_s']:.2f} s, exit "
                         f"{r['exit_code']}", "0 misses at 1000 Hz"))  # fmt: skip
        held = results[step]["highest_hz_without_misses"]
        rows.append((f"highest loop rate with 0 misses, {label}", f"{held} Hz", "1000 Hz"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{width}}  {b}   (goal: {c})" for a, b, c in rows)


def _run(args: argparse.Namespace) -> int:
    from drivers.bus import default_bus_spec, in_private_netns, private_netns_argv

    if default_bus_spec().interface == "udp_multicast" and not in_private_netns():
        if os.geteuid() != 0:
            print("rigctl bench: no vcan0 here, and UDP multicast needs a private network "
                  "namespace, which needs root", file=sys.stderr)  # fmt: skip
            return 2
        return subprocess.call(private_netns_argv([sys.executable, "-m", "rigctl.cli",
                                                   *sys.argv[1:]]))  # fmt: skip
    results: dict = {"machine": machine()}
    steps = [("compute", bench_compute), ("sim", bench_sim), ("campaign", bench_campaign)]
    with tempfile.TemporaryDirectory(prefix="rigctl-bench-") as tmp_name:
        tmp = Path(tmp_name)
        steps += [
            ("lockstep", lambda: bench_lockstep(tmp)),
            ("floor_idle", lambda: bench_floor(args.floor_s, False, args.rates)),
            ("floor_loaded", lambda: bench_floor(args.floor_s, True, args.rates)),
            ("lateness_idle", lambda: bench_lateness(tmp, args.lateness_s, loaded=False)),
            ("lateness_loaded", lambda: bench_lateness(tmp, args.lateness_s, loaded=True)),
            ("rates", lambda: bench_rates(tmp, args.rates, args.rate_s, loaded=False)),
            ("rates_loaded", lambda: bench_rates(tmp, args.rates, args.rate_s, loaded=True)),
        ]
        for name, step in steps:
            if name in args.skip:
                continue
            print(f"rigctl bench: {name} ...", file=sys.stderr, flush=True)
            results[name] = step()
    results["machine"]["load_1min_end"] = os.getloadavg()[0]
    print(table(results))
    if args.json:
        with writing("--json", args.json):
            args.json.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    return 0


def _rates(text: str) -> list[float]:
    try:
        rates = [float(r) for r in text.split(",")]
    except ValueError:
        rates = []
    if not rates or not all(0.0 < r <= 1000.0 for r in rates):
        raise argparse.ArgumentTypeError(f"{text!r}: expected rates in Hz, e.g. 20,50,100")
    return rates


STEPS = (
    "compute",
    "sim",
    "campaign",
    "lockstep",
    "floor_idle",
    "floor_loaded",
    "lateness_idle",
    "lateness_loaded",
    "rates",
    "rates_loaded",
)


def _steps(text: str) -> list[str]:
    steps = text.split(",")
    unknown = [s for s in steps if s not in STEPS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown step {unknown[0]!r}: expected {','.join(STEPS)}")
    return steps


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bench", help="speed and footprint, measured side by side",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--lateness-s", type=preflight.seconds(0.0, 3600.0), default=60.0,
                   help="s of 20 Hz real time per lateness run (default 60)")  # fmt: skip
    p.add_argument("--floor-s", type=preflight.seconds(0.0, 3600.0), default=60.0,
                   help="s of the empty loop per floor run (default 60)")  # fmt: skip
    p.add_argument("--rate-s", type=preflight.seconds(0.0, 3600.0), default=60.0,
                   help="s per loop rate (default 60)")  # fmt: skip
    p.add_argument("--rates", type=_rates, default=[20.0, 100.0, 250.0, 500.0, 1000.0],
                   help="loop rates to try, Hz (default 20,100,250,500,1000)")  # fmt: skip
    p.add_argument("--skip", type=_steps, default=[],
                   help=f"steps to leave out, of {','.join(STEPS)}")  # fmt: skip
    p.add_argument("--json", type=Path, help="write every figure here")
    p.set_defaults(func=_run)
