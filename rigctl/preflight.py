"""Every argument of a command checked before it opens a bus, applies real-time settings,
starts a process or runs a scenario: the scenario and its files, the bus, the DBC, the
numbers, and every output path (written by probing, never by creating directories). A
refusal is exit 2 with one line a problem, each naming the file:table.key or the option
and what is allowed."""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from rigctl.params import ConfigError, load_scenario

if TYPE_CHECKING:
    from drivers.bus import BusSpec
    from drivers.profile import RoleCodec
    from rigctl.params import Scenario

EXIT_REFUSED = 2


def seconds(lo: float, hi: float) -> Callable[[str], float]:
    """An argparse type: a finite number of seconds in (lo, hi]."""
    return _bounded(lo, hi, "seconds", lo_included=False)


def microseconds(hi: float) -> Callable[[str], float]:
    """An argparse type: a finite number of microseconds in [0, hi]."""
    return _bounded(0.0, hi, "microseconds", lo_included=True)


def _bounded(lo: float, hi: float, unit: str, lo_included: bool) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        above = value >= lo if lo_included else value > lo
        if not (math.isfinite(value) and above and value <= hi):
            bracket = "[" if lo_included else "("
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected {unit} in {bracket}{lo:g}, {hi:g}]"
            )
        return value

    return parse


def cpu_index(text: str) -> int:
    """An argparse type: one of the CPUs this process may run on."""
    allowed = sorted(os.sched_getaffinity(0))
    if not text.isdigit() or int(text) not in allowed:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected one of the CPUs available here, {allowed}"
        )
    return int(text)


def _writable_file(option: str, path: Path, suffix: str | None = None) -> str | None:
    """Why ``path`` cannot be written as the output of ``option`` (None if it can): its
    directory must exist; the file is probed by opening it for appending (nothing in an
    existing file changes; a file the probe created is removed)."""
    if suffix is not None and path.suffix != suffix:
        return f"{option} {path}: expected a {suffix} file"
    if not path.parent.is_dir():
        return f"{option} {path}: the directory {path.parent} does not exist (it is not created)"
    if path.is_dir():
        return f"{option} {path}: a directory, expected a file"
    existed = path.exists()
    try:  # non-blocking: a FIFO without a reader refuses at once instead of waiting
        os.close(os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NONBLOCK, 0o644))
    except OSError as exc:
        return f"{option} {path}: cannot write: {exc.strerror or exc}"
    finally:
        if not existed and path.exists():
            path.unlink()
    return None


def _writable_dir(option: str, path: Path) -> str | None:
    """Why ``path`` cannot take the files of ``option``: it must be a writable directory,
    or not exist in one (it is then created, and only it)."""
    target = path if path.exists() else path.parent
    if not target.is_dir():
        what = "not a directory" if path.exists() else f"the directory {path.parent} does not exist"
        return f"{option} {path}: {what}"
    try:
        with tempfile.TemporaryFile(dir=target):
            pass
    except OSError as exc:
        return f"{option} {path}: cannot write in {target}: {exc.strerror or exc}"
    return None


# python-can's log writers, chosen by the suffix (MDF4 through asammdf)
FRAME_LOG_FORMATS = (".log", ".asc", ".blf", ".csv", ".trc", ".mf4")


def frame_log_problem(option: str, path: Path) -> str | None:
    """Why ``path`` cannot be written as a frame log (None if it can)."""
    suffix = path.suffix.lower()
    if suffix not in FRAME_LOG_FORMATS:
        formats = ", ".join(FRAME_LOG_FORMATS)
        return f"{option} {path}: the format is chosen by the suffix: one of {formats}"
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        return f"{option} {path}: MDF4 needs asammdf: pip install 'rigctl[mf4]'"
    return None


def outputs(
    args: argparse.Namespace, *, rerun_files: Literal["controller", "rig", "both"] = "controller"
) -> list[str]:
    """The problems of every output option ``args`` has: --report, --json, --plot, --out
    (a directory), --trace, --rig-toml, --record, --export, --rerun (its mode, and for save:FILE.rrd
    the files written: the controller's, the rig's beside it, or "both")."""
    problems = []
    for option in ("report", "json", "export", "to"):
        if getattr(args, option, None):
            problems.append(_writable_file(f"--{option}", getattr(args, option)))
    for option in ("export", "to"):  # a frame log: its format by the suffix
        if getattr(args, option, None):
            problems.append(frame_log_problem(f"--{option}", Path(getattr(args, option))))
    if getattr(args, "out", None):
        problems.append(_writable_dir("--out", args.out))
    if getattr(args, "plot", None):
        problems.append(_writable_dir("--plot", args.plot))
        if importlib.util.find_spec("matplotlib") is None:
            problems.append("--plot: needs matplotlib (pip install 'rigctl[plot]')")
    if getattr(args, "trace", None):
        problems.append(_writable_file("--trace", args.trace, ".npz"))
    if getattr(args, "rig_toml", None):
        problems.append(_writable_file("--rig-toml", args.rig_toml, ".toml"))
    if getattr(args, "record", None):
        problems.append(_writable_file("--record", Path(args.record)))
    if getattr(args, "rerun", None):
        from rigctl.telemetry.rerun_link import parse_rerun_mode, truth_path

        try:
            mode = parse_rerun_mode(args.rerun)
        except ConfigError as exc:
            problems.append(str(exc))
        else:
            if mode.path is not None:
                files = {"controller": [mode.path], "rig": [truth_path(mode.path)]}
                files["both"] = files["controller"] + files["rig"]
                for path in files[rerun_files]:
                    problems.append(_writable_file(f"--rerun {args.rerun}", path))
    return [p for p in problems if p is not None]


def scenario(path: Path, problems: list[str]) -> Scenario | None:
    """The scenario, or None with its problems added."""
    try:
        return load_scenario(path)
    except ConfigError as exc:
        problems.extend(exc.problems)
        return None


def bus(text: str, problems: list[str]) -> BusSpec | None:
    from drivers.bus import BusConfigError, parse_bus_spec

    try:
        return parse_bus_spec(text)
    except BusConfigError as exc:
        problems.append(str(exc))
        return None


def role_codec(
    profile: Path | None, dbc: Path | None, problems: list[str], *, lockstep: bool = False
) -> RoleCodec | None:
    """The frames of ``--profile`` (default: the shipped layout), or of ``--dbc``: the
    shipped layout's message and signal names in another DBC file; None with the problems
    added."""
    import dataclasses

    from drivers.codec import DbcError, load_database
    from drivers.profile import ProfileError, RoleCodec, load_profile, shipped_profile

    if profile is not None and dbc is not None:
        problems.append("--dbc: a profile names its DBC; give --profile or --dbc, not both")
        return None
    try:
        if dbc is not None:
            p = dataclasses.replace(shipped_profile(), dbc=dbc, db=load_database(dbc))
        else:
            p = shipped_profile() if profile is None else load_profile(profile)
    except (DbcError, ProfileError) as exc:
        problems.append(str(exc))
        return None
    if lockstep and not p.has("sync_tick"):
        problems.append(f"--lockstep: the profile {p.source} maps no sync_tick")
        return None
    return RoleCodec(p)


def sensor_cycle(
    t_s_s: float, where: str, codec: RoleCodec, problems: list[str], *, lockstep: bool
) -> None:
    """Adds a problem (at ``where``, the file:key T_s came from) unless a real-time tick is
    at least the slowest sensor frame's cycle of the profile: a shorter tick would find that
    sensor without a new frame (stale, by the monitor's rule). Lockstep is exempt: the rig
    publishes once per tick."""
    slowest = codec.profile.slowest_sensor
    if not lockstep and t_s_s < slowest.cycle_s * (1.0 - 1e-9):
        problems.append(
            f"{where}: {t_s_s:g} s is shorter than the {1e3 * slowest.cycle_s:g} ms cycle of "
            f"{slowest.message} in the profile {codec.profile.source} (a tick would find no "
            f"new frame): give a profile with faster sensors (--profile "
            f"configs/profiles/hst_e2e_1ms.toml: 1 ms)"
        )


def outputs_first(
    command: Callable[[argparse.Namespace], int],
) -> Callable[[argparse.Namespace], int]:
    """``command`` run only if every output path of its arguments passes ``outputs``
    (for a command that does not check them itself)."""

    def checked(args: argparse.Namespace) -> int:
        problems = outputs(args)
        return refuse("rigctl", problems) if problems else command(args)

    return checked


def refuse(prog: str, problems: list[str]) -> int:
    """Each problem on its own line of stderr; the exit code of a refusal."""
    for problem in problems:
        print(f"{prog}: {problem}", file=sys.stderr)
    return EXIT_REFUSED
