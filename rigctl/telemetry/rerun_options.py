"""The Rerun options of the controller's and the rig's command lines, and the rig's truth
logger they ask for. Light: Rerun itself is imported only when ``--rerun`` is given, and
nothing of the controller at all (the virtual rig's process uses it)."""

from __future__ import annotations

import argparse
import os
import uuid
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rigctl.telemetry.rerun_link import RigTruthLogger

RECORDING_ID_ENV = "RIGCTL_RERUN_RECORDING_ID"


def _recording_id_default() -> str:
    return os.environ.get(RECORDING_ID_ENV) or uuid.uuid4().hex


def add_rerun_arguments(parser: argparse.ArgumentParser) -> None:
    """``--rerun`` and ``--rerun-recording-id``: for the controller and the virtual rig."""
    parser.add_argument(
        "--rerun",
        metavar="MODE",
        help="live traces in Rerun: spawn[:PORT] | serve[:PORT] | save:FILE.rrd (loopback only)",
    )
    parser.add_argument(
        "--rerun-recording-id",
        metavar="ID",
        default=_recording_id_default(),
        help=f"the Rerun recording the controller and the rig share (default: ${RECORDING_ID_ENV}"
        " or a new one)",
    )


def open_rig_truth(args: argparse.Namespace) -> RigTruthLogger | None:
    """The virtual rig's truth logger for ``--rerun`` / ``--rerun-recording-id`` (from
    :func:`add_rerun_arguments`), or None without ``--rerun``."""
    if not getattr(args, "rerun", None):
        return None
    from rigctl.telemetry.rerun_link import RigTruthLogger, parse_rerun_mode

    return RigTruthLogger(args.rerun_recording_id, parse_rerun_mode(args.rerun))
