"""``rigctl campaign SCENARIO... --samples N``: every controller on plants drawn from the
parameter uncertainty of configs/uncertainty.toml, on Dask.

Draws. ``np.random.SeedSequence(seed).spawn(N)`` gives draw i its own generator: it draws
δ uniform in [-r, r] for every parameter of ``[relative]`` (in sorted order) and the plant
runs with the scenario plant's value × (1 + δ), and the seed of its sensor noise. The
controllers keep the nominal design model, unless ``--identify [EXPERIMENT]`` commissions
each plant first, as on a rig: the identification experiment (configs/identify.toml by
default) runs on the drawn plant and every controller of that draw is designed on the
model ``rigctl identify`` fits to it (docs/identification.md). Every controller runs on
every draw (the same plant, the same noise), each run one ``rigctl sim`` of the scenario,
judged by the figures of ``rigctl compare`` (rigctl.compare.run_metrics, i.e. sim's report).

A run is *stable* when it finished with finite values and the torque error high-passed
at 2 Hz (sim's oscillation indicator) has an RMS of at most STABLE_OSCILLATION_NM over the
last 2 s; *out of saturation* when u_P was never clipped. A run that raises (a Riccati
equation without a solution, a worker lost, its plant's identification) is a row with
status ``failed`` and its error, and counts as neither.

Execution. A Dask task runs every controller on a chunk of a scenario's draws as one
batch (rigctl.sim.simulate_batch: each run's numbers are those of its own ``rigctl sim``,
to the last bit); with ``--identify`` each run is a task of its own, after its draw's fit,
itself one task a draw. Tasks are pure functions of (scenario, controllers, draws, design
models), so the table is the same for a given seed whatever the number of workers (its
rows are in task order, not completion order, and hold no timing). A LocalCluster of ``--workers``
single-threaded worker processes, on 127.0.0.1 only and without a dashboard, unless
``--scheduler ADDRESS`` names a running one (its workers need rigctl installed).

Outputs in ``--out DIR``: ``runs.csv`` (one row a run: the draw's factors and plant
values, the noise seed, with ``--identify`` the design model's fitted values
``model_NAME``, status, error and figures), ``summary.json`` (per scenario and
controller: runs, failed, median / p95 / worst torque RMS error after 2 s, fraction stable,
fraction out of saturation; the ratios of the full structure's median and p95 to the
gain-scheduled PI's) and ``hist_SCENARIO.png`` (the torque RMS error of each controller).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rigctl import interrupt, preflight
from rigctl.errors import RigctlError, writing
from rigctl.names import TRACE_COLUMNS
from rigctl.params import CONFIG_DIR, ConfigError, RigParams, read_toml

if TYPE_CHECKING:
    from rigctl.identify.plan import Experiment
    from rigctl.params import Scenario
    from rigctl.sim import SimResult

UNCERTAINTY_FILE = CONFIG_DIR / "uncertainty.toml"
MAX_RELATIVE = 0.9  # a factor 1 ± 0.9: no parameter reaches zero or changes sign
STABLE_OSCILLATION_NM = 0.5  # the nominal loops: 0.03-0.1 N·m (rigctl sim, "last 2 s")
DASK_MISSING = (
    "rigctl campaign runs on Dask, which is not installed: pip install 'rigctl[campaign]' "
    "(scripts/bootstrap dev installs it)"
)
# runs a task simulates at once (rigctl.sim.simulate_batch's speed grows with its size;
# the number is the same for any number of workers, so 2 workers against 1 is a measure of
# the parallel runs, not of the batch size), and the most memory their results may take
BATCH_MAX = 400
BATCH_BYTES = 512 << 20
RUN_TICK_BYTES = 8 * (len(TRACE_COLUMNS) + 3 * 3 + 6 * 6)  # a trace row, both eigenvalue maps
POLL_S = 0.1  # how often the wait for the runs looks at them and for a Ctrl-C
SUMMARY_METRIC = "torque_rms_error_nm"  # after the first 2 s, sim's headline figure


class CampaignError(RigctlError, RuntimeError):
    """The campaign cannot start: Dask missing, a scheduler that does not answer."""


@dataclass(frozen=True)
class Draw:
    """One plant of the campaign: its index, sensor-noise seed and parameter factors."""

    index: int
    noise_seed: int
    factors: tuple[tuple[str, float], ...]  # (RigParams name, factor 1 + δ), sorted


def load_uncertainty(path: Path = UNCERTAINTY_FILE) -> dict[str, float]:
    """``[relative]`` of an uncertainty file: RigParams name -> r in [0, MAX_RELATIVE];
    ConfigError naming file:relative.key for every problem."""
    data = read_toml(path)
    problems = [f"{path}:{key}: unknown table (the file holds [relative])"
                for key in sorted(data.keys() - {"relative"})]  # fmt: skip
    table = data.get("relative")
    if not isinstance(table, dict) or not table:
        raise ConfigError(*problems, f"{path}:relative: missing (a table of name = r)")
    names = {f.name for f in dataclasses.fields(RigParams)}
    out: dict[str, float] = {}
    for key, value in table.items():
        where = f"{path}:relative.{key}"
        if key not in names:
            problems.append(f"{where}: unknown plant parameter (a name of rigctl.params.RigParams)")
        elif (isinstance(value, bool) or not isinstance(value, int | float)
              or not 0.0 <= value <= MAX_RELATIVE):  # fmt: skip
            problems.append(f"{where}: expected a number in [0, {MAX_RELATIVE:g}], got {value!r}")
        else:
            out[key] = float(value)
    if problems:
        raise ConfigError(*problems)
    return out


def draws(uncertainty: dict[str, float], samples: int, seed: int) -> list[Draw]:
    """The campaign's plants (module docstring): draw i depends on (seed, i) alone."""
    names = sorted(uncertainty)
    r = np.array([uncertainty[n] for n in names])
    out = []
    for i, child in enumerate(np.random.SeedSequence(seed).spawn(samples)):
        rng = np.random.default_rng(child)
        delta = rng.uniform(-1.0, 1.0, len(names)) * r
        noise_seed = int(rng.integers(2**63))
        out.append(Draw(i, noise_seed, tuple(zip(names, (1.0 + delta).tolist(), strict=True))))
    return out


def drawn_plant(sc: Scenario, draw: Draw) -> RigParams:
    """The scenario's plant with draw's factors."""
    return dataclasses.replace(sc.plant, **{n: getattr(sc.plant, n) * f for n, f in draw.factors})


def drawn_scenario(
    sc: Scenario, draw: Draw, controller: str, model: RigParams | None = None
) -> Scenario:
    """The scenario on draw's plant with its noise seed, run by ``controller`` designed on
    ``model`` (the scenario's own by default)."""
    return dataclasses.replace(sc, plant=drawn_plant(sc, draw), seed=draw.noise_seed,
                               controller_name=controller,
                               model=sc.model if model is None else model)  # fmt: skip


def commission(sc: Scenario, draw: Draw, experiment: Experiment) -> RigParams:
    """The design model draw's plant is commissioned with: the scenario's model with what
    ``rigctl identify --simulate`` fits from ``experiment`` run on the plant, its sensor
    noise seeded by the draw (a Dask task: pure, no I/O)."""
    from rigctl.identify.experiment import run_on_plant
    from rigctl.identify.fit import fit

    return fit(run_on_plant(experiment, drawn_plant(sc, draw), draw.noise_seed), sc.model).rig


def _row_head(
    sc: Scenario, controller: str, draw: Draw, model: RigParams | None = None
) -> dict[str, Any]:
    from rigctl.identify.fit import FITTED

    row: dict[str, Any] = {"scenario": sc.name, "draw": draw.index, "controller": controller,
                           "noise_seed": draw.noise_seed}  # fmt: skip
    for name, factor in draw.factors:
        row[f"factor_{name}"] = factor
        row[name] = getattr(sc.plant, name) * factor
    if model is not None:
        row.update({f"model_{name}": getattr(model, name) for name in FITTED})
    return row


def failed_row(
    sc: Scenario, controller: str, draw: Draw, exc: BaseException, stage: str = ""
) -> dict[str, Any]:
    """The row of a run that raised (in ``stage``, when not the run itself): its error,
    NaN figures."""
    from rigctl.compare import METRIC_KEYS

    row = _row_head(sc, controller, draw)
    row.update(status="failed", error=f"{stage}{type(exc).__name__}: {exc}", stable=False,
               unsaturated=False)  # fmt: skip
    row.update(dict.fromkeys(METRIC_KEYS, math.nan))
    return row


def run_one(
    sc: Scenario, controller: str, draw: Draw, model: RigParams | None = None
) -> dict[str, Any]:
    """One run of the campaign as a table row, the controller designed on ``model`` (the
    scenario's by default; a Dask task: pure, no I/O)."""
    from rigctl.sim import simulate

    return _judged(sc, controller, draw, model,
                   lambda: simulate(drawn_scenario(sc, draw, controller, model)))  # fmt: skip


def run_batch(
    sc: Scenario,
    controllers: Sequence[str],
    chunk: Sequence[Draw],
    models: Sequence[RigParams | None],
) -> list[dict[str, Any]]:
    """The rows of :func:`run_one` for every controller on every draw of ``chunk`` (with
    its design model), in that order, simulated as one batch (a Dask task):
    rigctl.sim.simulate_batch gives every run the numbers of its own, so the rows are
    run_one's to the last bit. If the batch raises, the runs go one by one, and only
    those that raise are failed rows."""
    from rigctl.sim import simulate_batch

    runs = [(name, d, m) for name in controllers for d, m in zip(chunk, models, strict=True)]

    def one_by_one() -> list[dict[str, Any]]:
        return [run_one(sc, name, d, m) for name, d, m in runs]

    if len(chunk) == 1:  # a batch of one draw's runs is the slower way to the same numbers
        return one_by_one()
    try:
        results = simulate_batch([drawn_scenario(sc, d, name, m) for name, d, m in runs])
    except Exception:  # which run raised is for run_one to find
        return one_by_one()
    return [_judged(sc, name, d, m, lambda r=r: r)
            for (name, d, m), r in zip(runs, results, strict=True)]  # fmt: skip


def draws_per_task(sc: Scenario, controllers: int, samples: int, tasks_at_least: int) -> int:
    """How many draws a task of :func:`run_batch` takes: as many as make BATCH_MAX runs
    and BATCH_BYTES of results at most, fewer where that leaves a worker without a task."""
    per_run = sc.ticks * RUN_TICK_BYTES
    size = max(1, min(BATCH_MAX, BATCH_BYTES // per_run) // controllers)
    return max(1, min(size, math.ceil(samples / tasks_at_least)))


def _judged(
    sc: Scenario, controller: str, draw: Draw, model: RigParams | None,
    result_of: Callable[[], SimResult],
) -> dict[str, Any]:  # fmt: skip
    """The row of a run: its figures (rigctl.compare.run_metrics), or a failed row if the
    run or its figures raise."""
    from rigctl.compare import run_metrics

    try:
        result = result_of()
        metrics = run_metrics(result)
    except Exception as exc:  # recorded, not fatal (module docstring)
        return failed_row(sc, controller, draw, exc)
    row = _row_head(sc, controller, draw, model)
    finite = bool(np.isfinite(result.trace).all())
    row.update(
        status="ok",
        error="",
        stable=finite and metrics["torque_error_highpass_rms_tail_nm"] <= STABLE_OSCILLATION_NM,
        unsaturated=metrics["ticks_u_p_saturated"] == 0,
    )
    row.update(metrics)
    return row


Runner = Callable[["Scenario", str, Draw, "RigParams | None"], dict[str, Any]]
IDENTIFICATION_FAILED = "identification: "  # the error's prefix when the plant's fit raised


@contextlib.contextmanager
def dask_client(workers: int, scheduler: str | None = None) -> Iterator[Any]:
    """A Dask client: of a LocalCluster of ``workers`` processes on 127.0.0.1, or of the
    running scheduler at ``scheduler``."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:
        raise CampaignError(DASK_MISSING) from exc
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"--scheduler {scheduler}: cannot connect: {exc}") from exc
        with client:
            yield client
        return
    # loopback only, no dashboard; one thread a worker (the runs are CPU-bound numpy)
    with interrupt.deferred():  # a cluster cut off while it starts cannot close
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            worker_dashboard_address=None,
            silence_logs=logging.ERROR,
        )
    with cluster, Client(cluster) as client:
        interrupt.check()
        yield client


def run_campaign(
    client: Any,
    scenarios: Sequence[Scenario],
    controllers: Sequence[str],
    samples: int,
    seed: int,
    uncertainty: dict[str, float],
    runner: Runner = run_one,
    progress: bool = True,
    experiment: Experiment | None = None,
    batch: int | None = None,
) -> list[dict[str, Any]]:
    """Every controller on every draw of every scenario, as rows in task order; with an
    ``experiment``, each draw's controllers designed on the model :func:`commission` fits
    (one task a draw, which its runs wait for). A Ctrl-C while they run is polled
    (rigctl.interrupt), never raised inside Dask's callbacks.

    The runs of a scenario go in tasks of every controller on ``batch`` draws
    (:func:`run_batch`; by default :func:`draws_per_task`'s), which gives the rows of one
    run a task; with another ``runner`` or an ``experiment`` (whose failed fit must fail
    its own draw's runs alone) every run is a task of its own."""
    from tqdm import tqdm

    plants = draws(uncertainty, samples, seed)
    models = ({(i, d.index): client.submit(commission, sc, d, experiment, pure=False)
               for i, sc in enumerate(scenarios) for d in plants}
              if experiment is not None else {})  # fmt: skip
    batched = runner is run_one and experiment is None
    if batched:
        workers = max(1, len(client.scheduler_info()["workers"]))
        per_scenario = math.ceil(workers / len(scenarios))
        tasks = []
        for i, sc in enumerate(scenarios):
            size = batch or draws_per_task(sc, len(controllers), samples, per_scenario)
            tasks += [(i, sc, list(controllers), plants[j : j + size])
                      for j in range(0, samples, size)]  # fmt: skip
    else:
        tasks = [(i, sc, [name], [d]) for i, sc in enumerate(scenarios) for name in controllers
                 for d in plants]  # fmt: skip

    def submit(i: int, sc: Scenario, names: list[str], chunk: list[Draw]) -> Any:
        if batched:
            return client.submit(run_batch, sc, names, chunk, [None] * len(chunk), pure=False)
        d = chunk[0]
        return client.submit(runner, sc, names[0], d, models.get((i, d.index)), pure=False)

    futures = [submit(*task) for task in tasks]
    runs = samples * len(scenarios) * len(controllers)
    with (
        interrupt.deferred(),
        tqdm(total=runs, unit="run", disable=None if progress else True) as bar,
    ):
        done = 0
        while done < runs:
            interrupt.check()
            time.sleep(POLL_S)
            finished = sum(len(t[2]) * len(t[3])
                           for t, f in zip(tasks, futures, strict=True) if f.done())  # fmt: skip
            bar.update(finished - done)
            done = finished
    by_run = {}
    for (i, sc, names, chunk), future in zip(tasks, futures, strict=True):
        keys = [(name, d) for name in names for d in chunk]  # run_batch's order
        try:
            result = future.result()
            rows = result if isinstance(result, list) else [result]
        except Exception as exc:  # the runner or the fit raised, or a worker died: failed rows
            rows = []
            for name, d in keys:
                model = models.get((i, d.index))
                failed = model is not None and model.status == "error"
                rows.append(failed_row(sc, name, d, exc, IDENTIFICATION_FAILED if failed else ""))
        for (name, d), row in zip(keys, rows, strict=True):
            by_run[i, d.index, name] = row
    return [by_run[i, d.index, name] for i in range(len(scenarios)) for d in plants
            for name in controllers]  # fmt: skip


def simulated_s(scenarios: Sequence[Scenario], controllers: Sequence[str], samples: int) -> float:
    """The simulated seconds of a campaign: every controller on every draw of each scenario."""
    return samples * len(controllers) * sum(sc.duration_s for sc in scenarios)


def warm_worker(scenario_path: str) -> None:
    """In a worker (``client.run``), before a timed campaign: the imports and the
    gain-scheduled PI's table for the scenario's model, which the worker then caches."""
    from rigctl.control.gain_scheduled_pi import PiTuning, gain_schedule
    from rigctl.params import load_scenario

    sc = load_scenario(scenario_path)
    gain_schedule(sc.model, sc.t_s_s, PiTuning.of(sc.controller))


def timed_campaign(
    client: Any,
    scenario_path: Path,
    controllers: Sequence[str],
    samples: int,
    seed: int,
    uncertainty: dict[str, float],
    batch: int | None = None,
) -> tuple[list[dict[str, Any]], float]:
    """The campaign of one scenario on ``client``'s workers, warmed up first
    (:func:`warm_worker`), and the seconds from submitting its runs to the last result;
    ``batch``: run_campaign's."""
    from rigctl.params import load_scenario

    sc = load_scenario(scenario_path)
    client.run(warm_worker, str(scenario_path))
    start = time.perf_counter()
    rows = run_campaign(client, [sc], controllers, samples, seed, uncertainty, progress=False,
                        batch=batch)  # fmt: skip
    return rows, time.perf_counter() - start


def write_table(rows: list[dict[str, Any]], path: Path) -> None:
    """runs.csv: floats as repr (round-trip exact), so equal runs give equal bytes."""
    if not rows:
        path.write_text("")
        return
    columns = list(rows[0])
    for row in rows[1:]:
        columns += [k for k in row if k not in columns]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, columns, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per scenario and controller (module docstring); ratios full / gs_pi."""
    from rigctl.compare import BASELINE
    from rigctl.control.registry import DEFAULT_CONTROLLER

    out: dict[str, Any] = {}
    for sc in dict.fromkeys(r["scenario"] for r in rows):
        per: dict[str, Any] = {}
        for name in dict.fromkeys(r["controller"] for r in rows if r["scenario"] == sc):
            mine = [r for r in rows if r["scenario"] == sc and r["controller"] == name]
            ok = np.array([r[SUMMARY_METRIC] for r in mine if r["status"] == "ok"])
            per[name] = {
                "runs": len(mine),
                "failed": sum(r["status"] == "failed" for r in mine),
                "torque_rms_error_median_nm": float(np.median(ok)) if ok.size else math.nan,
                "torque_rms_error_p95_nm": float(np.percentile(ok, 95)) if ok.size else math.nan,
                "torque_rms_error_worst_nm": float(ok.max()) if ok.size else math.nan,
                "fraction_stable": sum(bool(r["stable"]) for r in mine) / len(mine),
                "fraction_unsaturated": sum(bool(r["unsaturated"]) for r in mine) / len(mine),
            }
        if DEFAULT_CONTROLLER in per and BASELINE in per:
            full, base = per[DEFAULT_CONTROLLER], per[BASELINE]
            per[f"ratio_{DEFAULT_CONTROLLER}/{BASELINE}"] = {
                k: full[k] / base[k] if base[k] > 0 else math.nan
                for k in ("torque_rms_error_median_nm", "torque_rms_error_p95_nm")
            }
        out[sc] = per
    return out


def format_summary(doc: dict[str, Any]) -> str:
    lines = [f"{'scenario':<12} {'controller':<8} {'runs':>5} {'failed':>6} {'median':>8} "
             f"{'p95':>8} {'worst':>8} {'stable':>7} {'unsat':>6}"]  # fmt: skip
    for sc, per in doc.items():
        for name, s in per.items():
            if name.startswith("ratio_"):
                lines.append(f"{'':<12} {name[6:]}: median {s['torque_rms_error_median_nm']:.3f}, "
                             f"p95 {s['torque_rms_error_p95_nm']:.3f}")  # fmt: skip
                continue
            lines.append(
                f"{sc:<12} {name:<8} {s['runs']:5d} {s['failed']:6d} "
                f"{s['torque_rms_error_median_nm']:8.3f} {s['torque_rms_error_p95_nm']:8.3f} "
                f"{s['torque_rms_error_worst_nm']:8.3f} {s['fraction_stable']:7.1%} "
                f"{s['fraction_unsaturated']:6.1%}"
            )
    lines.append("(torque RMS error after the first 2 s, N·m)")
    return "\n".join(lines)


def write_outputs(rows: list[dict[str, Any]], out_dir: Path, plot: bool = True) -> dict[str, Any]:
    """runs.csv, summary.json and (with matplotlib) hist_SCENARIO.png in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_table(rows, out_dir / "runs.csv")
    doc = summary(rows)
    (out_dir / "summary.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    if plot:
        from rigctl.plots import write_histograms

        for sc, per in doc.items():
            values = {name: np.array([r[SUMMARY_METRIC] for r in rows
                                      if r["scenario"] == sc and r["controller"] == name])
                      for name in per if not name.startswith("ratio_")}  # fmt: skip
            write_histograms(values, f"Torque RMS error over {len(next(iter(values.values())))} "
                             f"plants: {sc}", "torque RMS error after 2 s [N·m]",
                             out_dir / f"hist_{sc}.png")  # fmt: skip
    return doc


def _integer(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer >= lo."""

    def parse(text: str) -> int:
        if not text.isdigit() or int(text) < lo:
            raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= {lo}")
        return int(text)

    return parse


def _run(args: argparse.Namespace) -> int:
    """Ctrl-C is polled from the start (rigctl.interrupt): distributed's import, cluster
    and callbacks are where a raised KeyboardInterrupt was lost."""
    with interrupt.deferred():
        return _campaign(args)


def _campaign(args: argparse.Namespace) -> int:
    import importlib.util

    from rigctl.compare import controller_list

    problems = preflight.outputs(args)
    names = controller_list(args.controllers, problems)
    scenarios = [sc for p in args.scenarios if (sc := preflight.scenario(p, problems))]
    if len({sc.name for sc in scenarios}) != len(scenarios):
        problems.append("scenarios: two of them have the same [scenario] name")
    try:
        uncertainty = load_uncertainty(args.uncertainty)
    except ConfigError as exc:
        problems.extend(exc.problems)
    experiment = None
    if args.identify is not None:
        from rigctl.identify.plan import load_experiment

        try:
            experiment = load_experiment(args.identify)
        except ConfigError as exc:
            problems.extend(exc.problems)
    try:
        import distributed  # noqa: F401  (the campaign extra)
    except ImportError:
        problems.append(DASK_MISSING)
    if problems:
        return preflight.refuse("rigctl", problems)
    interrupt.check()
    plot = importlib.util.find_spec("matplotlib") is not None
    start = time.perf_counter()
    try:
        with dask_client(args.workers, args.scheduler) as client:
            where = args.scheduler or f"a LocalCluster of {args.workers} workers on 127.0.0.1"
            design = ("the nominal model" if experiment is None else
                      f"the model identified on each plant by {args.identify}")  # fmt: skip
            print(f"rigctl: {len(scenarios) * args.samples * len(names)} runs on {where}, "
                  f"the controllers designed on {design}")  # fmt: skip
            rows = run_campaign(client, scenarios, names, args.samples, args.seed, uncertainty,
                                experiment=experiment)  # fmt: skip
    except CampaignError as exc:
        print(f"rigctl: {exc}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - start
    with writing("--out", args.out):
        doc = write_outputs(rows, args.out, plot)
    print(format_summary(doc))
    sim_s = simulated_s(scenarios, names, args.samples)
    workers = "" if args.scheduler else f", {sim_s / wall / args.workers:.0f} per worker"
    included = "the cluster's start" + ("" if experiment is None else " and the identifications")
    print(f"rigctl: {len(rows)} runs in {wall:.1f} s ({sim_s:.0f} simulated s, "
          f"{sim_s / wall:.0f} per wall s{workers}, {included} included)")  # fmt: skip
    print(f"rigctl: wrote {args.out}/runs.csv, summary.json"
          + (", hist_*.png" if plot else " (no histograms: needs matplotlib)"))  # fmt: skip
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from rigctl.control.registry import CONTROLLERS
    from rigctl.identify.plan import DEFAULT_EXPERIMENT

    p = subparsers.add_parser(
        "campaign",
        help="every controller on plants drawn from the parameter uncertainty (Dask)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenarios", type=Path, nargs="+", metavar="SCENARIO", help="scenario TOMLs")
    p.add_argument("--samples", type=_integer(1), required=True, help="plants drawn")
    p.add_argument(
        "--seed", type=_integer(0), default=0, help="of the draws' SeedSequence (default 0)"
    )
    p.add_argument("--workers", type=_integer(1), default=os.cpu_count() or 1,
                   help="LocalCluster worker processes (default: the CPUs)")  # fmt: skip
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="a running Dask scheduler (tcp://HOST:PORT) instead of a LocalCluster",
    )
    p.add_argument("--controllers", metavar="A,B,...",
                   help=f"controllers to run (default: all, {','.join(CONTROLLERS)})")  # fmt: skip
    p.add_argument(
        "--uncertainty",
        type=Path,
        default=UNCERTAINTY_FILE,
        help="relative parameter ranges (default: configs/uncertainty.toml)",
    )
    p.add_argument(
        "--identify",
        type=Path,
        nargs="?",
        const=DEFAULT_EXPERIMENT,
        metavar="EXPERIMENT",
        help="commission each plant first: design its controllers on the model rigctl identify "
        "fits to this experiment run on it (default: configs/identify.toml)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.set_defaults(func=_run)
