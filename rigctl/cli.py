"""``rigctl``: the torque controller of the hydrostatic transmission test rig (Dang &
Aschemann) in virtual time (sim, compare, campaign), on a CAN bus (run, demo with the
virtual rig), and the tools around it (verify, replay, bench)."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bus import BUS_HELP
from rigctl import interrupt, preflight
from rigctl.analysis import verify
from rigctl.bench import register as register_bench
from rigctl.bus_monitor import register_monitor
from rigctl.bus_run import add_bus_arguments, close_sink, run_on_bus
from rigctl.campaign import register as register_campaign
from rigctl.cli_common import add_version, plain_help, run_command
from rigctl.compare import register as register_compare
from rigctl.config_show import register_config
from rigctl.control.registry import choose as choose_controller
from rigctl.errors import EXIT_OUTPUT, RigctlError, writing
from rigctl.export import register_export
from rigctl.identify.cli import register as register_identify
from rigctl.jog import register as register_jog
from rigctl.params import CONFIG_DIR, ConfigError
from rigctl.replay import register_replay
from rigctl.runtime.signals import die_with_parent
from rigctl.telemetry.sinks import add_telemetry_arguments

if TYPE_CHECKING:
    pass


def _serve_until_interrupted(mode: str) -> None:
    """Keep a served run's proxy up for viewers until Ctrl-C (which ends it, exit 0)."""
    from rigctl.telemetry.rerun_link import parse_rerun_mode

    url = parse_rerun_mode(mode).url
    print(f"rigctl: the run is served at {url} until Ctrl-C: connect a viewer with "
          f".venv/bin/rerun {url}", flush=True)  # fmt: skip
    with interrupt.ends_the_block():
        while True:
            time.sleep(3600.0)


def _sim(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from rigctl.control.dare import DareError
    from rigctl.runtime.safety import Cause
    from rigctl.sim import report, simulate, simulate_over_bus
    from rigctl.telemetry.rerun_options import open_rig_truth
    from rigctl.telemetry.sinks import open_sink

    problems = preflight.outputs(args)
    codec = preflight.role_codec(args.profile, None, problems)
    scenario = preflight.scenario(args.scenario, problems)
    if scenario is not None:
        scenario = choose_controller(scenario, args.controller, problems)
    if scenario is None or codec is None or problems:
        return preflight.refuse("rigctl", problems)
    try:
        sink, truth = open_sink(args, scenario, codec.profile), open_rig_truth(args)
    except (RigctlError, OSError) as exc:
        print(f"rigctl: telemetry: {exc}", file=sys.stderr)
        return 2
    with contextlib.ExitStack() as opened:  # closed last: a served run stays until Ctrl-C
        opened.callback(close_sink, sink)
        if truth is not None:
            opened.callback(close_sink, truth)
        try:
            if args.record:  # every frame: through the runtime and the rig, on an in-memory bus
                result, outcome = simulate_over_bus(scenario, sink, truth, codec.profile)
                if outcome.exit_code:
                    print(f"rigctl: {outcome.message}", file=sys.stderr)
                    return outcome.exit_code
            else:
                with tqdm(total=scenario.ticks, unit="tick", disable=None, leave=False) as bar:
                    result = simulate(scenario, lambda n: bar.update(n - bar.n), sink, truth,
                                      codec.quantisers())  # fmt: skip
        except (DareError, np.linalg.LinAlgError) as exc:  # a valid but failing design
            print(f"rigctl: numerical failure: {exc}", file=sys.stderr)
            return int(Cause.NUMERICAL)
        rep = report(result)
        print(
            f"{rep['scenario']}: {rep['ticks']} ticks ({scenario.controller_name}), torque RMS "
            f"error after 2 s {rep['torque_rms_error_nm']:.3f} N·m "
            f"({rep['torque_rms_error_percent_of_range']:.2f} % of "
            f"{rep['torque_range_nm']:.1f} N·m), "
            f"max {rep['torque_max_error_nm']:.3f} N·m, "
            f"α_M RMS error {rep['alpha_m_rms_error']:.4f}, "
            f"ρ_max {rep['max_closed_loop_spectral_radius']:.3f}, "
            f"{rep['realtime_factor']:.0f}× real time"
        )
        print(
            f"  whole run: RMS {rep['torque_rms_error_whole_run_nm']:.3f} N·m; settled (outside "
            f"1 s after the start and each step): RMS {rep['torque_rms_error_settled_nm']:.3f} N·m "
            f"({rep['torque_rms_error_settled_percent_of_range']:.2f} %), max "
            f"{rep['torque_max_error_settled_nm']:.3f} N·m; oscillation (high-passed error RMS): "
            f"{rep['torque_error_highpass_rms_settled_nm']:.3f} settled, "
            f"{rep['torque_error_highpass_rms_tail_nm']:.3f} last 2 s; ticks saturated: "
            f"u_P {rep['ticks_u_p_saturated']}, u_M {rep['ticks_u_m_saturated']}"
        )
        if rep["steps"]:
            print(
                f"  {rep['steps']} steps: overshoot ≤ {rep['step_overshoot_max_percent']:.1f} %, "
                f"2 % settling ≤ {rep['step_settling_max_s']:.2f} s"
            )
        if args.report:
            with writing("--report", args.report):
                args.report.write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")
        if args.plot:
            from rigctl.plots import write_figures

            with writing("--plot", args.plot):
                for path in write_figures(result, args.plot):
                    print(f"wrote {path}")
        if args.rerun and args.rerun.startswith("serve"):
            _serve_until_interrupted(args.rerun)
    return 0


def _run(args: argparse.Namespace) -> int:
    from drivers.bus import is_hardware

    problems = preflight.outputs(args)
    spec = preflight.bus(args.bus, problems)
    codec = preflight.role_codec(args.profile, args.dbc, problems, lockstep=args.lockstep)
    scenario = preflight.scenario(args.scenario, problems)
    if scenario is not None:
        scenario = choose_controller(scenario, getattr(args, "controller", None), problems)
    if scenario is not None and codec is not None:
        preflight.sensor_cycle(scenario.t_s_s, f"{args.scenario}:scenario.t_s_s", codec,
                                problems, lockstep=args.lockstep)  # fmt: skip
    if scenario is None or spec is None or codec is None or problems:
        return preflight.refuse("rigctl", problems)
    # before anything goes on the bus: a real rig runs only a certified configuration
    if (args.require_certificate or is_hardware(spec)) and not args.allow_uncertified:
        if scenario.controller_name != "full":  # rigctl verify linearises the full structure
            print(f"rigctl: refusing to arm: the certificate covers the full structure only, "
                  f"not {scenario.controller_name}; --allow-uncertified overrides",
                  file=sys.stderr)  # fmt: skip
            return 2
        cert = verify.certify(
            scenario.model, scenario.controller, scenario.t_s_s, until_refuted=True
        )
        if not cert.certified:
            print(
                f"rigctl: refusing to arm: the configuration is not certified (rigctl verify "
                f"--scenario {args.scenario}); --allow-uncertified overrides",
                file=sys.stderr,
            )
            return 2
        print(
            f"rigctl: configuration certified (controller γ {cert.controller.rate:.4f}, "
            f"observer γ {cert.observer.rate:.4f})"
        )
    return run_on_bus(args, spec, codec, scenario)


DEMO_RRD = Path("out/demo/demo.rrd")


def _demo(args: argparse.Namespace) -> int:
    """Virtual rig (a child process) and controller on the embedded default bus, with the
    live view: a Rerun viewer where there is a screen, else Rerun served on loopback."""
    import os

    from drivers.bus import in_private_netns, private_netns_argv
    from rigctl.telemetry.rerun_options import RECORDING_ID_ENV

    # before the namespace or the rig starts
    problems: list[str] = []
    spec = preflight.bus(args.bus, problems)
    scenario = preflight.scenario(args.scenario, problems)
    if spec is None or scenario is None:
        return preflight.refuse("rigctl", problems)
    private_netns = spec.interface == "udp_multicast" and not in_private_netns()
    if args.rerun == "auto":
        # a viewer where there is a screen, else served on loopback; from inside a private
        # network namespace no viewer outside can connect: record to a file instead (the
        # demo's own default directory is the one output directory that is created)
        screen = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        args.rerun = f"save:{DEMO_RRD}" if private_netns else "spawn" if screen else "serve"
        if private_netns:
            DEMO_RRD.parent.mkdir(parents=True, exist_ok=True)
    problems = preflight.outputs(args, rerun_files="both")
    if problems:
        return preflight.refuse("rigctl", problems)
    if args.rerun.startswith("save:") and not in_private_netns():  # said once, outside
        from rigctl.telemetry.rerun_link import truth_path

        rrd = Path(args.rerun.partition(":")[2])
        print(f"rigctl: live traces to {rrd} and {truth_path(rrd)}; view them with: "
              f".venv/bin/rerun {rrd} {truth_path(rrd)}")  # fmt: skip
    common = ["--bus", str(spec), "--scenario", str(args.scenario), "--rerun", args.rerun,
              "--rerun-recording-id", args.rerun_recording_id,
              *(["--lockstep"] if args.lockstep else []),
              *(["--profile", str(args.profile)] if args.profile else [])]  # fmt: skip
    if private_netns:
        if os.geteuid() != 0:
            print("rigctl: no vcan0 here, and UDP multicast needs a private network namespace,"
                  " which needs root (or: sudo modprobe vcan and create vcan0)",
                  file=sys.stderr)  # fmt: skip
            return 2
        print("rigctl: no vcan0 here: UDP multicast in a private network namespace")
        record = ["--record", args.record] if args.record else []
        argv = [sys.executable, "-m", "rigctl.cli", "demo", *common, *record]
        return _supervise(subprocess.Popen(private_netns_argv(argv), preexec_fn=die_with_parent))
    os.environ[RECORDING_ID_ENV] = args.rerun_recording_id
    # its own session: a terminal's Ctrl-C reaches the controller only, which commands the
    # safe values first; the rig is stopped after (and dies with us if we are killed)
    rig = subprocess.Popen([sys.executable, "-m", "virtual_rig.cli", *common],
                           start_new_session=True, preexec_fn=die_with_parent)  # fmt: skip
    try:
        args.trace = args.report = args.dbc = None
        args.wait_rearm, args.rig_timeout, args.cpu = False, 30.0, None
        args.spin_us = None  # the mode's default
        args.require_certificate = args.allow_uncertified = False
        return _run(args)
    finally:
        rig.terminate()
        try:
            rig.wait(timeout=10)
        except subprocess.TimeoutExpired:
            rig.kill()
            rig.wait()


def _supervise(child: subprocess.Popen) -> int:
    """Forward SIGINT and SIGTERM to ``child``, wait for it, return its exit code (128 +
    the signal's number if a signal ended it, as a shell reports it)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: child.send_signal(signum))
    code = child.wait()
    return 128 - code if code < 0 else code


def add_controller_argument(parser: argparse.ArgumentParser) -> None:
    from rigctl.control.registry import CONTROLLERS

    names = ", ".join(f"{name} ({text})" for name, (_, text) in CONTROLLERS.items())
    parser.add_argument("--controller", metavar="NAME",
                        help=f"the controller (default: the scenario's [controller] name, "
                             f"else full): {names}")  # fmt: skip


def _epilog() -> str:
    """Examples, and the exit codes: the safe-stop causes from their enum."""
    from rigctl.runtime.safety import Cause

    stops = [c for c in Cause if c not in (Cause.NONE, Cause.INTERNAL)]
    causes = "\n".join(f"  {int(c):<4} {c.name}" for c in stops)
    return f"""examples:
  rigctl demo                                    virtual rig + controller, live in Rerun
  rigctl sim configs/scenarios/paper.toml --report report.json --record sim.mcap
  rigctl run --scenario S.toml --bus pcan:PCAN_USBBUS1,bitrate=500000 --record run.mcap
  rigctl replay run.mcap                         the recording through the controller again
  rigctl export run.mcap --to run.blf
  rigctl config show S.toml

exit codes:
  0    done
  1    a divergence (replay) or no certificate (verify)
  2    a bad configuration, option or path, before any work
{causes}
       (the cause of a run's safe stop)
  {int(Cause.INTERNAL):<4} a defect of rigctl (please report it)
  {EXIT_OUTPUT:<4} the work was done, an output could not be written
  130  interrupted (Ctrl-C)"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rigctl", description=__doc__, epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add_version(parser)
    sub = parser.add_subparsers(
        dest="command", required=True, help="what to do (rigctl COMMAND --help: its options)"
    )
    sim = sub.add_parser("sim", help="closed loop against the virtual plant, in virtual time")
    sim.add_argument("scenario", type=Path, help="a scenario TOML (configs/scenarios/*.toml)")
    sim.add_argument("--report", type=Path, help="write the JSON report here")
    sim.add_argument("--plot", type=Path, metavar="DIR", help="write PNGs like Figs. 7-13 here")
    sim.add_argument("--profile", type=Path, metavar="TOML",
                     help="quantise the measurements and commands as this rig profile's frames "
                          "do (configs/profiles/*.toml; default: the shipped hst_e2e.toml); "
                          "with --record both sides speak it")  # fmt: skip
    add_controller_argument(sim)
    add_telemetry_arguments(sim)
    sim.set_defaults(func=_sim)
    verify.register(sub)

    run = sub.add_parser("run", help="the controller on a CAN bus (real time or lockstep)")
    run.add_argument("--scenario", type=Path, required=True, help="a scenario TOML")
    run.add_argument("--wait-rearm", action="store_true",
                     help="after a fault, hold the safe values and wait for SIGUSR1")  # fmt: skip
    run.add_argument(
        "--require-certificate",
        action="store_true",
        help="check the LMI certificate before arming (always on a CAN adapter)",
    )
    run.add_argument("--allow-uncertified", action="store_true",
                     help="arm even if the configuration is not certified")  # fmt: skip
    add_controller_argument(run)
    add_bus_arguments(run)
    run.set_defaults(func=_run)
    register_jog(sub)

    demo = sub.add_parser("demo", help="virtual rig + controller on the default bus")
    demo.add_argument(
        "--scenario",
        type=Path,
        default=CONFIG_DIR / "scenarios" / "paper.toml",
        help="a scenario TOML (default: the package's configs/scenarios/paper.toml)",
    )
    demo.add_argument(
        "--bus",
        default="auto",
        help=BUS_HELP,
    )
    demo.add_argument("--lockstep", action="store_true", help="as fast as the CPU allows")
    demo.add_argument("--profile", type=Path, metavar="TOML",
                      help="the frame layout of both (configs/profiles/*.toml)")  # fmt: skip
    add_telemetry_arguments(demo)
    demo.set_defaults(func=_demo, rerun="auto")
    register_replay(sub)
    register_export(sub)
    register_config(sub)
    register_monitor(sub)
    register_compare(sub)
    register_campaign(sub)
    register_bench(sub)
    register_identify(sub)
    for name in ("verify", "bench"):  # commands that do not check their outputs themselves
        command = sub.choices[name]
        command.set_defaults(func=preflight.outputs_first(command.get_default("func")))
    plain_help(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command("rigctl", lambda: _dispatch(build_parser().parse_args(argv)))


def _dispatch(args: argparse.Namespace) -> int:
    try:
        return args.func(args)
    except ConfigError as exc:
        return preflight.refuse("rigctl: configuration error", list(exc.problems))


if __name__ == "__main__":
    sys.exit(main())
