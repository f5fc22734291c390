"""Generated configuration files — valid, invalid, malformed — against the loader and the
command lines.

Each example is the shipped rig.toml, controller.toml and paper scenario with a few
mutations: a key set to a generated value (in range, out of range, NaN/inf, booleans,
strings, lists, tables, huge integers), a key deleted, an unknown key or table added, a
[[fault]] table, a ``base``, or a whole file replaced by bytes (not UTF-8, not TOML), a
directory or nothing. Properties:

- in process (RIGCTL_PROPERTY_EXAMPLES examples, 2000 by default): loading either
  succeeds or raises ConfigError, never another exception; every line of the error names
  one of the files and a key (or says why the whole file is unreadable); a value the
  declared range refuses is named by its file:table.key; an example whose mutations are
  all in range and independent of the others loads and carries the values;
- as commands (RIGCTL_PROPERTY_CLI_EXAMPLES, 200 by default): ``rigctl sim``, ``rigctl run
  --bus virtual:...`` (against a virtual rig in a thread when the files load) and
  ``virtual-rig`` exit 0 or 2 (run: or the exit code of a safety cause), never with an
  exception; a refusal prints one file:key line a problem and puts no frame on the bus
  (a listener on the channel) and opens no bus at all;
- as processes (``python -m``, RIGCTL_PROPERTY_PROCESS_EXAMPLES, 5 by default): rigctl sim
  and virtual-rig the same, and never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from drivers.codec import signal
from rigctl.params import (
    CONFIG_DIR,
    FAULT_TARGETS,
    FAULTS,
    T_S_RANGE_S,
    ConfigError,
    ControllerParams,
    RigParams,
    SafetyParams,
    load_scenario,
)
from rigctl.runtime.safety import Cause

from . import cli_probe

EXAMPLES = int(os.environ.get("RIGCTL_PROPERTY_EXAMPLES", "2000"))
CLI_EXAMPLES = int(os.environ.get("RIGCTL_PROPERTY_CLI_EXAMPLES", "200"))
PROCESS_EXAMPLES = int(os.environ.get("RIGCTL_PROPERTY_PROCESS_EXAMPLES", "5"))

SHIPPED = {
    "rig": tomllib.loads((CONFIG_DIR / "rig.toml").read_text()),
    "controller": tomllib.loads((CONFIG_DIR / "controller.toml").read_text()),
    "scenario": tomllib.loads((CONFIG_DIR / "scenarios" / "paper.toml").read_text()),
}
CLASSES = {"rig": (RigParams,), "controller": (ControllerParams, SafetyParams)}
FIELDS = {which: {f.name: f for cls in classes for f in dataclasses.fields(cls)}
          for which, classes in CLASSES.items()}  # fmt: skip
# Parameters whose valid values interact with others at load (envelope, references, T_s):
# a value in their own range may still be refused, so no outcome is predicted for them.
COUPLED = {
    "omega_p_min_rad_per_s", "omega_p_max_rad_per_s", "omega_m_min_rad_per_s",
    "omega_m_max_rad_per_s", "eps_m", "k_m_per_v", "u_m_limit_v", "v_m_m3_per_rad",
    "alpha_m_max_rad", "dp_max_pa", "t_up_s", "t_um_s", "stale_ticks",
    "gs_phase_margin_min_deg", "gs_phase_margin_max_deg",
}  # fmt: skip
FILE_LEVEL = re.compile(r": (no such configuration file|a directory, not a configuration file|"
                        r"cannot read: .*|not UTF-8 text .*|not valid TOML: .*)$")  # fmt: skip
_SEGMENT = r'(?:[A-Za-z0-9_-]+|"(?:[^"\\]|\\.)*")(?:\[\d+\])?'
KEYED = re.compile(rf":{_SEGMENT}(?:\.{_SEGMENT})*: \S")


# ------------------------------------------------------------------------ TOML writing


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"


def _tables_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dumps(doc: dict[str, Any], prefix: str = "") -> str:
    """A TOML document: plain keys first, then tables, then arrays of tables."""
    plain = [(k, v) for k, v in doc.items() if not isinstance(v, dict) and not _tables_array(v)]
    lines = [f"{_key(k)} = {_value(v)}" for k, v in plain]
    for k, v in doc.items():
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, dict):
            lines += [f"[{name}]", dumps(v, name)]
        elif _tables_array(v):
            for table in v:
                lines += [f"[[{name}]]", "\n".join(f"{_key(a)} = {_value(b)}"
                                                   for a, b in table.items())]  # fmt: skip
    return "\n".join(lines)


# ------------------------------------------------------------------------ strategies

texts = st.text(st.characters(blacklist_categories=("Cs", "Cc")), max_size=12)
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
odd_floats = non_finite | st.sampled_from([-0.0, 5e-324, 1e308, -1e308])
junk = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    odd_floats,
    texts,
    st.lists(st.floats(-1e3, 1e3), max_size=3),
    st.dictionaries(st.sampled_from(["a", "t_s", "value"]), st.integers(0, 3), max_size=2),
)


def leaf_paths(doc: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in doc.items():
        if isinstance(v, dict):
            out += leaf_paths(v, (*prefix, k))
        else:
            out.append((*prefix, k))
    return out


PATHS = {which: leaf_paths(doc) for which, doc in SHIPPED.items()}


def ranged(which: str, name: str) -> st.SearchStrategy[Any]:
    """Values inside a parameter's declared range (its ends included), by its metadata
    and the DBC: what the loader must accept for an uncoupled parameter."""
    f = FIELDS[which][name]
    if "lo" not in f.metadata:
        return st.booleans()
    m = f.metadata
    lo, hi = m["lo"], m["hi"]
    if m["dbc"] is not None:
        sig = signal(*m["dbc"])
        hi = min(hi, -sig.minimum, sig.maximum) if m["symmetric"] else min(hi, sig.maximum)
        lo = lo if m["symmetric"] else max(lo, sig.minimum)
    if f.type in ("int", int):
        return st.integers(lo, hi)
    first = lo
    inside = st.floats(first, hi)
    return st.one_of(inside, st.sampled_from([first, hi])) | (
        st.just(0.0) if m["or_zero"] else st.nothing()
    )


def outside(which: str, name: str) -> st.SearchStrategy[Any]:
    """Values the declared type or range refuses."""
    f = FIELDS[which][name]
    m = f.metadata
    wrong_type = st.one_of(
        texts,
        st.lists(st.integers(), max_size=2),
        st.dictionaries(texts, st.integers(), max_size=1),
    )
    if "lo" not in m:
        return st.one_of(wrong_type, st.integers(), st.floats(allow_nan=True))
    lo, hi = m["lo"], m["hi"]
    integer = f.type in ("int", int)
    if integer:
        below = st.integers(max_value=lo - 1) if lo > -(2**63) else st.nothing()
        above = st.integers(min_value=hi + 1, max_value=2**63 - 1)
        return st.one_of(wrong_type, st.booleans(), st.floats(allow_nan=True), below, above)
    below = st.floats(max_value=lo, exclude_max=True).filter(
        lambda v: not (m["or_zero"] and v == 0)
    )
    above = st.floats(min_value=hi, exclude_min=True)
    return st.one_of(wrong_type, st.booleans(), non_finite, below, above)


@st.composite
def mutation(draw) -> dict[str, Any]:
    which = draw(st.sampled_from(["rig", "controller", "scenario"]))
    kind = draw(st.sampled_from(
        ["valid"] * 4 + ["invalid"] * 2 + ["junk", "delete", "unknown", "fault", "base", "bytes",
                                            "dir", "missing"]))  # fmt: skip
    if kind in ("valid", "invalid") and which != "scenario":
        path = draw(st.sampled_from(PATHS[which]))
        name = path[-1]
        value = draw(ranged(which, name) if kind == "valid" else outside(which, name))
        return {"which": which, "kind": kind, "path": path, "value": value}
    if kind in ("valid", "invalid"):  # scenario: the head's numbers and name
        key = draw(st.sampled_from(["seed", "name", "duration_s", "t_s_s"]))
        good = {"seed": st.integers(0, 2**63 - 1), "name": texts.filter(bool),
                "duration_s": st.floats(0.05, 80.0), "t_s_s": st.just(0.05)}  # fmt: skip
        bad = {"seed": st.one_of(st.integers(max_value=-1), st.floats(), st.booleans(), texts),
               "name": st.one_of(st.just(""), st.integers(), st.booleans(), st.floats()),
               "duration_s": st.one_of(st.floats(max_value=0.0499), st.floats(min_value=86400.01),
                                       non_finite,
                                       st.booleans(), texts, st.lists(st.integers(), max_size=2)),
               # below the loader's own bound (1 ms since c033599; 10 ms here before, so
               # that a draw between them, 0.0078125 s, was taken for an error in session 18)
               "t_s_s": st.one_of(st.floats(max_value=T_S_RANGE_S[0], exclude_max=True),
                                  st.floats(min_value=0.51),
                                  st.booleans(), texts, non_finite)}  # fmt: skip
        value = draw(good[key] if kind == "valid" else bad[key])
        return {"which": which, "kind": kind, "path": ("scenario", key), "value": value}
    if kind in ("junk", "delete"):
        return {"which": which, "kind": kind, "path": draw(st.sampled_from(PATHS[which])),
                "value": draw(junk)}  # fmt: skip
    if kind == "unknown":
        table = draw(st.sampled_from([(), *sorted({p[:-1] for p in PATHS[which]})]))
        key = draw(st.from_regex(r"[a-z][a-z_]{0,8}", fullmatch=True))
        return {"which": which, "kind": kind, "path": (*table, f"x_{key}"), "value": draw(junk)}
    if kind == "fault":
        fields = {
            "name": st.one_of(st.sampled_from(FAULTS), junk),
            "target": st.one_of(st.sampled_from(sorted(FAULT_TARGETS)), junk),
            "start_s": st.one_of(st.floats(0, 100), junk),
            "duration_s": st.one_of(st.floats(0, 100), junk),
            "param": st.one_of(st.floats(-1e9, 1e9), junk),
            "when": junk,
        }
        table = {k: draw(v) for k, v in fields.items() if draw(st.booleans())}
        return {"which": "scenario", "kind": "fault", "value": table}
    if kind == "base":
        return {"which": "scenario", "kind": kind,
                "value": draw(st.sampled_from(["s.toml", "../rig.toml", "nowhere.toml", "", "."]))}  # fmt: skip
    if kind == "bytes":
        return {"which": which, "kind": kind, "value": draw(st.one_of(
            st.binary(max_size=40), st.just(b"\xff\xfe[scenario]\n"), st.just(b"[pump\n"),
            st.just(b"a = [" * 2000), st.just(b"x = 1\nx = 2\n")))}  # fmt: skip
    return {"which": which, "kind": kind}


def _set(doc: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for k in path[:-1]:
        doc = doc.setdefault(k, {}) if isinstance(doc.get(k, {}), dict) else {}
    doc[path[-1]] = value


def _delete(doc: dict[str, Any], path: tuple[str, ...]) -> None:
    for k in path[:-1]:
        doc = doc.get(k, {}) if isinstance(doc.get(k, {}), dict) else {}
    doc.pop(path[-1], None)


class Example:
    """One generated configuration directory and what the loader must say about it."""

    def __init__(self, root: Path, mutations: list[dict[str, Any]], duration_s: float | None):
        self.dir = root / "configs"
        (self.dir / "scenarios").mkdir(parents=True)
        self.scenario = self.dir / "scenarios" / "s.toml"
        self.files = {"scenario": self.scenario, "rig": self.scenario.parent / "../rig.toml",
                      "controller": self.scenario.parent / "../controller.toml"}  # fmt: skip
        docs = json.loads(json.dumps(SHIPPED))  # a deep copy
        if duration_s is not None:
            docs["scenario"]["scenario"]["duration_s"] = duration_s
        raw: dict[str, Any] = {}
        self.expected: dict[tuple[str, str], str] = {}  # (file, key) -> the mutation's kind
        self.predictable = True  # every mutation valid and uncoupled: it must load
        self.values: dict[tuple[str, str], Any] = {}
        for m in mutations:
            which, kind = m["which"], m["kind"]
            raw.pop(which, None)
            if kind in ("valid", "invalid", "junk", "delete", "unknown"):
                _set(docs[which], m["path"], m["value"]) if kind != "delete" else _delete(
                    docs[which], m["path"])  # fmt: skip
                key = ".".join(m["path"])
                self.expected.pop((which, key), None)
                self.values.pop((which, m["path"][-1]), None)
                if (
                    kind == "invalid"
                    or kind == "unknown"
                    or (kind == "delete" and which != "scenario")
                ):
                    self.expected[(which, key)] = kind
                if kind == "valid" and m["path"][-1] not in COUPLED:
                    self.values[(which, m["path"][-1])] = m["value"]
                else:
                    self.predictable = False
            elif kind == "fault":
                docs["scenario"].setdefault("fault", []).append(m["value"])
                self.predictable = False
            elif kind == "base":
                docs["scenario"]["scenario"]["base"] = m["value"]
                self.predictable = False
            else:
                raw[which] = m
                self.predictable = False
        # a file broken as a whole names no keys of its own; without a readable scenario
        # (or with a base, which may be unreadable) its rig and controller are not read
        for which in raw:
            self.expected = {k: v for k, v in self.expected.items() if k[0] != which}
        if "scenario" in raw or "base" in docs["scenario"].get("scenario", {}):
            self.expected = {}
        for which, path in self.files.items():
            m = raw.get(which)
            if m is None:
                path.write_text(dumps(docs[which]) + "\n")
            elif m["kind"] == "bytes":
                path.write_bytes(m["value"])
            elif m["kind"] == "dir":
                path.mkdir()
        self.known = [str(p) for p in self.files.values()] + [
            str(self.scenario.parent / b) for b in ("nowhere.toml", "", ".")
        ]  # fmt: skip

    def check_message(self, problems: list[str]) -> None:
        """Every problem names one of the files, then a key or why the file is unreadable;
        every value refused by its declared range is named."""
        assert problems
        for line in problems:
            file = next((f for f in sorted(self.known, key=len, reverse=True)
                         if line.startswith(f + ":")), None)  # fmt: skip
            assert file is not None, line
            rest = line[len(file) :]
            assert FILE_LEVEL.match(rest) or KEYED.match(rest), line
        for (which, key), kind in self.expected.items():
            prefix = f"{self.files[which]}:{key}"
            assert any(line.startswith(prefix) and line[len(prefix)] in ":[." for line in problems), (
                kind, prefix, problems)  # fmt: skip


def load_or_problems(example: Example) -> list[str] | None:
    """None if the files load; the problems if ConfigError; any other exception escapes."""
    try:
        scenario = load_scenario(example.scenario)
    except ConfigError as exc:
        assert str(exc).splitlines() == list(exc.problems)
        return list(exc.problems)
    for (which, name), value in example.values.items():
        params = {"rig": scenario.model, "controller": scenario.controller}.get(which, scenario)
        if which == "controller" and not hasattr(params, name):  # the [safety] table's
            params = scenario.safety
        assert getattr(params, name) == value, (which, name, value)
    return None


def workdir():
    return tempfile.TemporaryDirectory(prefix="rigctl-property-")


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutation(), max_size=4))
def test_generated_files_load_or_are_refused_naming_file_and_key(mutations):
    with workdir() as tmp:
        example = Example(Path(tmp), mutations, None)
        problems = load_or_problems(example)
        event("loads" if problems is None else "refused")
        if problems is not None:
            example.check_message(problems)
        else:
            assert not example.expected
        if example.predictable:
            assert problems is None


SAFETY_EXITS = {int(c) for c in Cause if c != Cause.NONE}


def rig_thread(example: Example, channel: str) -> cli_probe.Rig | None:
    """A lockstep virtual rig on ``channel`` if the files load (else no rig to run against)."""
    try:
        return cli_probe.lockstep_rig(load_scenario(example.scenario), channel)
    except ConfigError:
        return None


def check_command(example: Example, watched: cli_probe.Watched, prog: str,
                  refused_by_loader: bool, ok: set[int]) -> None:  # fmt: skip
    assert watched.code in ok | {2}, (prog, watched.code, watched.stderr)
    if watched.code == 2:
        assert watched.started_nothing, (prog, watched)
        lines = watched.stderr.splitlines()
        assert all(line.startswith(f"{prog}: ") for line in lines), lines
        example.check_message([line.removeprefix(f"{prog}: ") for line in lines])
    assert (watched.code == 2) == refused_by_loader, (prog, watched.code, watched.stderr)


@settings(max_examples=CLI_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutation(), max_size=3), st.sampled_from([0.1, 0.25]))
def test_commands_exit_0_or_2_and_put_nothing_on_the_bus_when_refused(mutations, duration_s):
    with workdir() as tmp:
        example = Example(Path(tmp), mutations, duration_s)
        refused = load_or_problems(example) is not None
        path = str(example.scenario)
        check_command(example, cli_probe.rigctl(["sim", path]), "rigctl", refused, {0, 5})
        channel = cli_probe.new_channel()
        run = cli_probe.rigctl(["run", "--scenario", path, "--bus", f"virtual:{channel}",
                                "--lockstep", "--rig-timeout", "5"], channel,
                               rig=rig_thread(example, channel))  # fmt: skip
        check_command(example, run, "rigctl", refused, {0} | SAFETY_EXITS)
        event(f"rigctl run exit {run.code}")
        rig = cli_probe.virtual_rig(["--scenario", path, "--bus", "virtual:rig", "--duration",
                                     "0.02"], "rig")  # fmt: skip
        check_command(example, rig, "virtual-rig", refused, {0})


@settings(max_examples=PROCESS_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(st.lists(mutation(), max_size=3), st.sampled_from([0.1, 0.25]))
def test_entry_points_as_processes_never_end_in_a_traceback(mutations, duration_s):
    """The same through ``python -m``, as a user runs them: what imports at start-up in a
    fresh interpreter is covered too (the bus is watched in process, above)."""
    with workdir() as tmp:
        example = Example(Path(tmp), mutations, duration_s)
        refused = load_or_problems(example) is not None
        for prog, argv, ok in (
            ("rigctl", ["rigctl.cli", "sim", str(example.scenario)], {0, 5}),
            ("virtual-rig", ["virtual_rig.cli", "--scenario", str(example.scenario), "--bus",
                             "virtual:x", "--duration", "0.02"], {0}),
        ):  # fmt: skip
            out = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True,
                                 timeout=120)  # fmt: skip
            assert "Traceback" not in out.stderr, out.stderr
            assert out.returncode in ok | {2}, (prog, out.returncode, out.stderr)
            assert (out.returncode == 2) == refused, (prog, out.returncode, out.stderr)
            if refused:
                lines = out.stderr.splitlines()
                assert all(line.startswith(f"{prog}: ") for line in lines), lines
                example.check_message([line.removeprefix(f"{prog}: ") for line in lines])


def test_the_generator_reaches_every_outcome():
    """The strategy is not vacuous: loading succeeds, is refused by a key, and is refused
    for a whole file, each in a fixed sample of examples."""
    outcomes = set()

    @settings(max_examples=150, deadline=None, database=None, derandomize=True)
    @given(st.lists(mutation(), max_size=4))
    def sample(mutations):
        with workdir() as tmp:
            problems = load_or_problems(Example(Path(tmp), mutations, None))
            if problems is None:
                outcomes.add("loads")
            else:
                outcomes.update("file" if FILE_LEVEL.search(p) else "key" for p in problems)

    sample()
    assert outcomes == {"loads", "key", "file"}
