"""A TOML file read over the file its ``base`` names, for configurations that differ from
another in a few keys (scenarios, rig profiles): one resolution of the chain, each format
with its own reading of a file and its own merge."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

Tables = dict[str, Any]


def read_over_base(
    path: Path,
    head: str,
    read: Callable[[Path], Tables],
    merge: Callable[[Tables, Tables], Tables],
    error: Callable[[str], Exception],
    seen: tuple[Path, ...] = (),
) -> Tables:
    """The tables of ``path`` over those of the file its ``[head] base`` names (relative to
    ``path``; itself read so, down the chain): ``read`` reads one file, ``merge(below,
    above)`` puts a file's tables over its base's; ``base`` is taken out of the result.
    ``error(message)`` is raised, naming file:head.base, for a circular chain, a base that
    is not a file name or one that is not there."""
    if path.resolve() in seen:
        raise error(f"{path}:{head}.base: circular base")
    data = read(path)
    table = data.get(head)
    base = table.pop("base", None) if isinstance(table, dict) else None
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise error(f"{path}:{head}.base: expected a file name, got {base!r}")
    below_path = path.parent / base
    if not below_path.is_file():
        raise error(f"{path}:{head}.base: {below_path}: no such file")
    below = read_over_base(below_path, head, read, merge, error, (*seen, path.resolve()))
    return merge(below, data)
