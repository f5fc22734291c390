"""``rigctl identify``: fit the rig model's parameters to an experiment's data and write a
rig TOML with their provenance (docs/identification.md).

    rigctl identify --simulate [--plant RIG.toml] [--seed N]   the experiment on the virtual
                                                              plant, in virtual time
    rigctl identify --from RECORDING.mcap                     the ticks of any recorded run
    rigctl identify --on-rig --bus B --record EXP.mcap        the experiment on the rig: as
                                                              rigctl jog plays it, recorded,
                                                              then fitted

Fitted: the servo lags and gains (T_uP, k_P, T_uM, k_M), C_H, the leakage, J_V, d_V and the
Coulomb friction, each with its 95 % interval and a verdict (identified: within ±2 %;
uncertain; not identifiable: the prior is kept). The geometry and the rest come from the
prior rig TOML (--prior). On the rig the experiment runs with every safety of rigctl jog
(the deadman on stdin, the valve neutral on a fault, DP_LIMIT beyond the experiment's
dp_abort_pa; set the pump drive to the speed each pass announces); an experiment that does
not end normally is not fitted and its exit code is the command's. Exit 0 when every
parameter is identified or uncertain, 1 when one is not identifiable (the TOML is written
all the same), 2 for bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from rigctl import preflight
from rigctl.errors import writing
from rigctl.identify.experiment import from_recording, run_on_plant
from rigctl.identify.plan import DEFAULT_EXPERIMENT, load_experiment
from rigctl.jog import add_jog_arguments
from rigctl.jog import run as run_jog
from rigctl.params import CONFIG_DIR, ConfigError, load_rig
from rigctl.recording.reader import RecordingError, read_recording, recorded_period_s

DEFAULT_RIG = CONFIG_DIR / "rig.toml"


def _run(args: argparse.Namespace) -> int:
    # imported here: every rigctl process (the real-time controller among them) builds
    # this parser, and scipy.optimize (the fit's) is not the loop's memory
    from rigctl.identify.fit import fit
    from rigctl.identify.report import rig_toml, table

    problems = preflight.outputs(args)
    if not args.simulate and args.plant:
        problems.append("--plant: only with --simulate (a recording has its own plant)")
    if args.on_rig and not args.record:
        problems.append("--on-rig: needs --record FILE.mcap (the fit reads the recording)")
    if args.record and not args.on_rig:
        problems.append("--record: only with --on-rig (the experiment's recording)")
    try:
        prior = load_rig(args.prior)
        exp = load_experiment(args.experiment)
        plant = load_rig(args.plant) if args.plant else prior
    except ConfigError as exc:
        problems.extend(exc.problems)
    if problems:
        return preflight.refuse("rigctl identify", problems)
    if args.on_rig:
        code = run_jog(argparse.Namespace(**vars(args), sequence=args.experiment))
        if code != 0:
            print(f"rigctl identify: the experiment did not end normally (exit {code}): "
                  "nothing fitted", file=sys.stderr)  # fmt: skip
            return code
        args.recording = Path(args.record)
    if args.recording:
        try:
            rec = read_recording(args.recording)
            data = from_recording(rec, recorded_period_s(rec))
        except (RecordingError, ConfigError) as exc:
            return preflight.refuse("rigctl identify", [str(exc)])
        source = (
            f"the experiment {args.experiment} on the rig ({args.bus}), recorded in "
            f"{args.recording}"
            if args.on_rig
            else f"the recording {args.recording}"
        )
    else:
        data = run_on_plant(exp, plant, args.seed)
        source = (f"the experiment {args.experiment} on the virtual plant "
                  f"{args.plant or args.prior} (noise seed {args.seed})")  # fmt: skip
    start = time.perf_counter()
    result = fit(data, prior)
    print(table(result))
    print(f"rigctl identify: fitted {data.samples} samples of {source} in "
          f"{time.perf_counter() - start:.1f} s")  # fmt: skip
    if args.rig_toml:
        provenance = [
            f"Identified by rigctl identify on {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from",
            f"{source}, {data.samples} samples at {data.t_s_s:g} s;",
            f"prior {args.prior}; residual rms Δp {result.dp_residual_rms_pa:.4g} Pa, ω_M "
            f"{result.omega_m_residual_rms_rad_per_s:.4g} rad/s. A comment above a value is",
            "the prior's; the comment beside it says where the value comes from.",
        ]
        try:
            text = rig_toml(result, args.prior.read_text(), provenance)
        except ValueError as exc:
            return preflight.refuse("rigctl identify", [f"--prior {args.prior}: {exc}"])
        with writing("--rig-toml", args.rig_toml):
            args.rig_toml.write_text(text)
        load_rig(args.rig_toml)  # what was written loads as a rig (else a ConfigError, exit 2)
        print(f"rigctl identify: wrote {args.rig_toml}")
    if args.json:
        doc = {
            "source": source,
            "samples": data.samples,
            "estimates": [dataclasses.asdict(e) | {"verdict": e.verdict} for e in result.estimates],
            "dp_residual_rms_pa": result.dp_residual_rms_pa,
            "omega_m_residual_rms_rad_per_s": result.omega_m_residual_rms_rad_per_s,
            "dp_noise_pa": result.dp_noise_pa,
            "omega_m_noise_rad_per_s": result.omega_m_noise_rad_per_s,
            "weakest": result.weakest,
        }
        with writing("--json", args.json):
            args.json.write_text(json.dumps(doc, indent=2) + "\n")
    unseen = [e.name for e in result.estimates if e.verdict == "not identifiable"]
    if unseen:
        print(f"rigctl identify: not identifiable from this data: {', '.join(unseen)}",
              file=sys.stderr)  # fmt: skip
    return 1 if unseen else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "identify",
        help="fit the rig model's parameters to an experiment (on the rig, the virtual plant "
        "or a recording)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--simulate", action="store_true",
                        help="run the experiment on the virtual plant (virtual time)")  # fmt: skip
    source.add_argument("--from", dest="recording", type=Path, metavar="RECORDING",
                        help="fit the ticks of a recording (.mcap)")  # fmt: skip
    source.add_argument("--on-rig", action="store_true",
                        help="run the experiment on the rig over --bus as rigctl jog does "
                             "(deadman, safe stops), record it in --record, fit it")  # fmt: skip
    p.add_argument("--prior", type=Path, default=DEFAULT_RIG,
                   help="the rig TOML to start from: geometry and the values not fitted "
                        "(default: the package's configs/rig.toml)")  # fmt: skip
    p.add_argument("--experiment", type=Path, default=DEFAULT_EXPERIMENT,
                   help="the experiment TOML (default: configs/identify.toml)")  # fmt: skip
    p.add_argument("--plant", type=Path, metavar="RIG.toml",
                   help="--simulate: the virtual plant's parameters, which the fit is not "
                        "told (default: the prior's)")  # fmt: skip
    p.add_argument("--seed", type=int, default=1, help="--simulate: the sensor noise's seed")
    p.add_argument("--rig-toml", type=Path, metavar="OUT.toml",
                   help="write the identified rig TOML here")  # fmt: skip
    p.add_argument("--json", type=Path, help="write the estimates here (.json)")
    add_jog_arguments(p)  # --on-rig's: the bus, the scenario, the deadman, --record
    p.set_defaults(func=_run)
