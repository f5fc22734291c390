"""Dependencies run one way: every import between project modules, at module level, in a
function or under TYPE_CHECKING, goes from a layer to one it may use, and none closes a
cycle."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rigctl", "drivers", "virtual_rig")

# module (or package prefix) -> layer; the longest prefix decides
LAYER_OF = {
    "rigctl.names": "base",
    "rigctl.errors": "base",
    "rigctl.numbers": "base",
    "rigctl.toml_base": "base",
    "drivers": "drivers",
    "rigctl.params": "config",
    "rigctl.control": "control",
    "virtual_rig": "rig",
    "rigctl.telemetry": "telemetry",
    "rigctl.recording": "telemetry",
    "rigctl.runtime": "runtime",
    "rigctl.analysis": "analysis",
    "rigctl.analysis.compute_bench": "app",  # it runs the simulation to measure the tick
    # applications: they wire the layers together
    "rigctl": "app",
    "virtual_rig.cli": "app",
}
# layer -> the layers it may import (besides its own)
ALLOWED = {
    "base": set(),
    "drivers": {"base"},
    "config": {"base", "drivers"},
    "control": {"base", "drivers", "config"},
    "rig": {"base", "drivers", "config"},
    "telemetry": {"base", "drivers", "config", "control"},
    "runtime": {"base", "drivers", "config", "control", "telemetry"},
    "analysis": {"base", "drivers", "config", "control", "rig"},
    "app": {"base", "drivers", "config", "control", "rig", "telemetry", "runtime", "analysis"},
}


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            modules[name] = path
    return modules


def layer(module: str) -> str:
    prefixes = [p for p in LAYER_OF if module == p or module.startswith(p + ".")]
    return LAYER_OF[max(prefixes, key=len)]


def imported(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``module`` imports anywhere in its file."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            names = [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in modules:  # `from pkg import name`: name or pkg
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


MODULES = project_modules()
GRAPH = {m: imported(m, p, MODULES) for m, p in MODULES.items()}


def test_the_walk_sees_imports_in_functions_and_under_type_checking():
    # known edges of each kind, so a walk that missed a kind would fail here
    assert "rigctl.recording.writer" in GRAPH["rigctl.telemetry.sinks"]  # in a function
    assert "rigctl.telemetry.rerun_link" in GRAPH["rigctl.sim"]  # under TYPE_CHECKING
    assert "drivers.codec" in GRAPH["rigctl.params"]  # at module level


def test_every_module_has_a_layer():
    assert {layer(m) for m in MODULES} <= ALLOWED.keys()


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_go_down_the_layers(module):
    mine = layer(module)
    wrong = {
        f"{module} ({mine}) -> {dep} ({layer(dep)})"
        for dep in GRAPH[module]
        if layer(dep) != mine and layer(dep) not in ALLOWED[mine]
    }
    assert not wrong


def test_no_import_cycle():
    done: set[str] = set()
    cycles = []

    def visit(module: str, stack: list[str]) -> None:
        if module in stack:
            cycles.append(" -> ".join([*stack[stack.index(module) :], module]))
            return
        if module in done:
            return
        for dep in sorted(GRAPH[module]):
            visit(dep, [*stack, module])
        done.add(module)

    for module in sorted(GRAPH):
        visit(module, [])
    assert not cycles


def closure(module: str) -> set[str]:
    """Every project module ``module`` imports, directly or through others."""
    seen, todo = set(), [module]
    while todo:
        for dep in GRAPH[todo.pop()] - seen:
            seen.add(dep)
            todo.append(dep)
    return seen


def test_the_rig_process_never_imports_the_controller():
    # the virtual rig runs as a process of its own: its entry point, and all it imports
    # (lazily too), reach neither the laws, the runtime's loop nor the controller's records
    reached = closure("virtual_rig.cli")
    assert {m for m in reached if layer(m) == "control"} == set()
    assert {"rigctl.runtime.loop", "rigctl.telemetry.record", "rigctl.sim"} & reached == set()
