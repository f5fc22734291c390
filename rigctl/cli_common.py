"""What the two command lines, ``rigctl`` and ``virtual-rig``, share: ``--version``, help
texts in plain text, and the end of a command that is interrupted or cannot write an
output: one line, never a traceback."""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
from collections.abc import Callable
from importlib.metadata import version
from pathlib import Path

from rigctl import interrupt
from rigctl.errors import EXIT_OUTPUT, OutputError, writing

# :role:`target`, :role:`~a.b.name` (shown as name) or :role:`text <target>` (shown as text)
_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`(~?)([^`<]*?)\s*(?:<[^>]*>)?`")
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)


def plain_text(text: str) -> str:
    """``text`` without the reStructuredText markup of the project's docstrings."""

    def role(match: re.Match[str]) -> str:
        tilde, target = match.groups()
        return target.rpartition(".")[2] if tilde else target

    return _LITERAL.sub(r"\1", _ROLE.sub(role, text))


def plain_help(parser: argparse.ArgumentParser) -> None:
    """Turn the description, epilog and every option's help of ``parser`` and of its
    subcommands into plain text (many descriptions are module docstrings)."""
    for attr in ("description", "epilog"):
        text = getattr(parser, attr)
        if text:
            setattr(parser, attr, plain_text(text))
    for action in parser._actions:
        if action.help and action.help is not argparse.SUPPRESS:
            action.help = plain_text(action.help)
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:  # the subcommands' one-line help
                choice.help = plain_text(choice.help or "")
            for sub in action.choices.values():
                plain_help(sub)


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: the program's name and the installed rigctl package's version."""
    parser.add_argument("--version", action="version",
                        version=f"%(prog)s {version('rigctl')}")  # fmt: skip


def run_command(prog: str, command: Callable[[], int]) -> int:
    """``command()``'s exit code. Ctrl-C (SIGINT) is one line and 130, the shell's 128 + the
    signal's number; an output that could not be written after the work is one line naming
    its option, and EXIT_OUTPUT. A reader of stdout that went away (``| head``) ends it
    quietly with 128 + SIGPIPE, as the shell's tools do. A Ctrl-C that a library swallowed
    (rigctl.interrupt) still ends the command as interrupted."""
    try:
        with interrupt.handling():
            code = command()
            interrupt.check()
            return code
    except KeyboardInterrupt:
        print(f"{prog}: interrupted (SIGINT)", file=sys.stderr)
        return 128 + signal.SIGINT
    except BrokenPipeError:
        # Python would report the pipe again when it flushes stdout at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OutputError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_OUTPUT


def write_output(prog: str, option: str, path: Path, write: Callable[[], object]) -> bool:
    """``write()`` the output of ``option`` after the work; if it fails, one line naming it
    and False (for a command whose own outcome decides its exit code first)."""
    try:
        with writing(option, path):
            write()
    except OutputError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return False
    return True
