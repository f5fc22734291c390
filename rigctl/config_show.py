"""``rigctl config show SCENARIO``: the configuration a scenario resolves to, as TOML.

Every value as loaded (the scenario's base files, rig and controller files and plant
overrides applied), grouped by the table each key belongs to in its file: ``[scenario]``
with its references, ``[model.*]`` (the rig the controller is designed with),
``[plant.*]`` (what the virtual rig simulates), ``[controller.*]``, ``[safety]`` and
``[[faults]]``.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import tomli_w

from rigctl import preflight
from rigctl.params import Scenario


def _tables(params: Any) -> dict[str, dict[str, Any]]:
    """A parameter dataclass's values by the TOML table each field belongs to."""
    out: dict[str, dict[str, Any]] = {}
    for f in dataclasses.fields(params):
        out.setdefault(f.metadata["table"], {})[f.name] = getattr(params, f.name)
    return out


def resolved_toml(sc: Scenario) -> str:
    """The scenario's resolved configuration (see the module's docstring)."""
    refs = {name: {"t_s": list(r.t_s), "value": list(r.value)}
            for name, r in (("alpha_m_ref", sc.alpha_m_ref), ("tau_m_ref_nm", sc.tau_m_ref_nm),
                            ("omega_p_rad_per_s", sc.omega_p_rad_per_s))}  # fmt: skip
    head = {"name": sc.name, "source": str(sc.source), "duration_s": sc.duration_s,
            "t_s_s": sc.t_s_s, "seed": sc.seed, "controller": sc.controller_name}  # fmt: skip
    doc: dict[str, Any] = {
        "scenario": head | refs,
        "model": _tables(sc.model),
        "plant": _tables(sc.plant),
        "controller": _tables(sc.controller),
        "safety": dataclasses.asdict(sc.safety),
    }
    if sc.faults:
        doc["faults"] = [{k: v for k, v in dataclasses.asdict(f).items() if v is not None}
                         for f in sc.faults]  # fmt: skip
    return tomli_w.dumps(doc)


def show(args: argparse.Namespace) -> int:
    problems: list[str] = []
    sc = preflight.scenario(args.scenario, problems)
    if sc is None:
        return preflight.refuse("rigctl config show", problems)
    print(resolved_toml(sc), end="")
    return 0


def register_config(subparsers: argparse._SubParsersAction) -> None:
    """Add ``config show`` to a ``rigctl`` subparsers object."""
    config = subparsers.add_parser("config", help="the configuration a scenario resolves to")
    sub = config.add_subparsers(dest="config_command", required=True, help="show")
    p = sub.add_parser("show", help="print the resolved configuration as TOML", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("scenario", type=Path, help="a scenario TOML")
    p.set_defaults(func=show)
