"""``rigctl jog SEQUENCE.toml``: scripted servo commands for commissioning a rig.

The sequence is a TOML in the format of an identification experiment (configs/jog/*.toml,
configs/identify.toml; docs/identification.md): ``[experiment]`` its tick ``t_s`` and the
pump speeds ``omega_p_rad_per_s`` it runs at, pass after pass; ``[limits]`` the amplitude
and rate limits of u_P and u_M and the abort pressure ``dp_abort_pa``; ``[[segment]]``
step / hold / ramp / chirp segments. Every command is limited before anything starts.

The commands go out through the runtime of ``rigctl run``, with all of its safety: the
arming handshake, the sensor checks, the safe values (u_P neutral, u_M holding the motor
angle) on any fault, on a stop and when the sequence ends, and a safe stop DP_LIMIT
(exit 8) as soon as a measured |Δp| passes ``dp_abort_pa``.

The deadman: the operator holds the jog by confirming on stdin (Enter, or any line) at
least every ``--deadman-s`` seconds; when no confirmation came for longer, the jog ends
in a safe stop DEADMAN (exit 9); end of input (Ctrl-D, a closed pipe) stops confirming.
``--unattended`` runs without it, on a software bus only (vcan, UDP multicast, virtual):
a jog of a real rig needs its operator. Ctrl-C ends it with the safe values, exit 130.

The scenario (``--scenario``, default configs/scenarios/paper.toml) gives the rig model,
the observer's weights and the safety settings; a virtual rig (``virtual-rig --jog
SEQUENCE.toml``) takes from it its plant, noise seed and faults. Its references are not
used: the pump drive runs at the sequence's speeds (a real rig's drive must be set to
them; each pass is announced), the torque follows nothing. ``--record`` keeps every frame
and tick, for ``rigctl identify --from``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from rigctl import preflight
from rigctl.identify.plan import jog_scenario, load_experiment, passes
from rigctl.params import ConfigError
from rigctl.runtime.safety import Cause, SafetyFault

DEFAULT_DEADMAN_S = 2.0
DEADMAN_RANGE_S = (0.2, 30.0)


class Deadman:
    """The operator's confirmations: every line read from ``lines`` (in a thread of its
    own) is one. :meth:`check` raises SafetyFault(DEADMAN), once, when none came for
    longer than ``timeout_s``, counted from the construction."""

    def __init__(
        self,
        timeout_s: float,
        lines: Iterable[str] = (),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.timeout_s = timeout_s
        self._clock = clock
        self._last = clock()
        self._fired = False
        self.confirmations = 0
        threading.Thread(target=self._read, args=(lines,), daemon=True).start()

    def _read(self, lines: Iterable[str]) -> None:
        for _ in lines:
            self.confirm()

    def confirm(self) -> None:
        self._last = self._clock()
        self.confirmations += 1

    def check(self) -> None:
        silent_s = self._clock() - self._last
        if not self._fired and silent_s > self.timeout_s:
            self._fired = True
            raise SafetyFault(Cause.DEADMAN, f"deadman: no confirmation for {silent_s:.1f} s "
                                             f"(--deadman-s {self.timeout_s:g})")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """The ``jog`` subcommand."""
    from drivers.bus import is_hardware
    from rigctl.bus_run import run_on_bus
    from rigctl.control.jog import SequencePlayer

    problems = preflight.outputs(args)
    spec = preflight.bus(args.bus, problems)
    codec = preflight.role_codec(args.profile, args.dbc, problems, lockstep=args.lockstep)
    base = preflight.scenario(args.scenario, problems)
    exp = None
    try:
        exp = load_experiment(args.sequence)
    except ConfigError as exc:
        problems.extend(exc.problems)
    if args.unattended and spec is not None and is_hardware(spec):
        problems.append(f"--unattended: not on a CAN adapter ({spec}): a jog of a real rig "
                        "needs its operator's deadman")  # fmt: skip
    if exp is not None and codec is not None:
        preflight.sensor_cycle(exp.t_s_s, f"{exp.source}:experiment.t_s", codec, problems,
                               lockstep=args.lockstep)  # fmt: skip
    if base is None or exp is None or spec is None or codec is None or problems:
        return preflight.refuse("rigctl", problems)
    scenario, commands = jog_scenario(base, exp)
    print(f"rigctl jog: {exp.source}: {scenario.ticks} ticks ({scenario.duration_s:g} s); "
          f"u_P in [{commands[:, 0].min():.3f}, {commands[:, 0].max():.3f}] V, u_M in "
          f"[{commands[:, 1].min():.3f}, {commands[:, 1].max():.3f}] V; safe stop beyond "
          f"|Δp| {1e-6 * exp.dp_abort_pa:g} MPa")  # fmt: skip
    for start_s, omega_p in passes(exp):
        print(f"rigctl jog: from {start_s:g} s the pump drive at {omega_p:g} rad/s")
    deadman = None
    if not args.unattended:
        deadman = Deadman(args.deadman_s, sys.stdin)
        print(f"rigctl jog: hold the deadman: Enter at least every {args.deadman_s:g} s "
              "(Ctrl-C stops)", flush=True)  # fmt: skip
    player = SequencePlayer(scenario.model, scenario.controller, scenario.t_s_s, commands,
                            scenario.alpha_m_ref(0.0))  # fmt: skip
    guard = None if deadman is None else deadman.check
    info = {"jog": str(args.sequence)}  # a recording names its sequence (replay refuses it)
    return run_on_bus(args, spec, codec, scenario, controller=player, guard=guard,
                      dp_abort_pa=exp.dp_abort_pa, run_info=info)  # fmt: skip


def add_jog_arguments(p: argparse.ArgumentParser) -> None:
    """The options of a sequence played on a bus: ``rigctl jog``'s, and ``rigctl identify
    --on-rig``'s (the identification experiment is such a sequence)."""
    from rigctl.bus_run import add_bus_arguments
    from rigctl.params import CONFIG_DIR

    p.add_argument("--scenario", type=Path, default=CONFIG_DIR / "scenarios" / "paper.toml",
                   help="the rig, observer weights and safety settings (default: the "
                        "package's configs/scenarios/paper.toml, references unused)")  # fmt: skip
    p.add_argument("--deadman-s", type=preflight.seconds(*DEADMAN_RANGE_S),
                   default=DEFAULT_DEADMAN_S,
                   help="the longest time between two confirmations on stdin (default "
                        f"{DEFAULT_DEADMAN_S:g} s)")  # fmt: skip
    p.add_argument("--unattended", action="store_true",
                   help="no deadman (on a software bus only: vcan, UDP, virtual)")  # fmt: skip
    add_bus_arguments(p)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "jog",
        help="scripted servo commands for commissioning, with the runtime's safety",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sequence", type=Path, metavar="SEQUENCE",
                   help="a sequence TOML (configs/jog/*.toml, configs/identify.toml)")  # fmt: skip
    add_jog_arguments(p)
    p.set_defaults(func=run)
