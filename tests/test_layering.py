"""The packages' imports point one way: fwuav_drake <- expert <- learn <- lab, with no import circle;
nothing imports ``lab`` (the unadopted work), and no test of the shipped layers needs it.

Every ``import``/``from`` statement of every module is read with ``ast``, at any depth (lazy imports
inside functions count too), and resolved to a module of this project.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("fwuav_drake", "expert", "learn", "lab")  # each may import only those before it


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _project_modules() -> dict[str, Path]:
    return {_module_name(p): p for layer in LAYERS for p in (ROOT / layer).rglob("*.py")}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that module ``name`` imports (a ``from pkg import mod`` names ``pkg.mod``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            targets = [stem] + [f"{stem}.{a.name}" for a in node.names]
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _project_modules()
    return {n: _imports(n, p, modules) for n, p in modules.items()}


def test_layers_point_one_way():
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    bad = sorted(f"{a} imports {b}" for a, deps in _graph().items() for b in deps
                 if rank[b.split(".")[0]] > rank[a.split(".")[0]])
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_no_import_circle():
    graph = _graph()
    # A module importing its own package's __init__ (or the reverse) is how packages expose names;
    # count only edges between modules that are not ancestors of each other.
    edges = {a: {b for b in deps if not (a.startswith(b + ".") or b.startswith(a + "."))} for a, deps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(edges[n]):
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(edges):
        if n not in state:
            visit(n)
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_walker_sees_lazy_and_relative_imports(tmp_path):
    """The walker itself: a lazy upward import inside a function and a relative import are found."""
    modules = {"fwuav_drake": ROOT, "fwuav_drake.a": ROOT, "fwuav_drake.b": ROOT, "learn": ROOT, "learn.x": ROOT}
    src = tmp_path / "a.py"
    src.write_text("from .b import thing\n\ndef f():\n    from learn import x\n")
    assert _imports("fwuav_drake.a", src, modules) == {"fwuav_drake.b", "learn", "learn.x"}


def test_nothing_imports_lab():
    bad = sorted(f"{a} imports {b}" for a, deps in _graph().items() if not a.startswith("lab")
                 for b in deps if b.split(".")[0] == "lab")
    assert not bad, "imports of lab:\n" + "\n".join(bad)
    # lab is found by the command line only through its entry point, like every command module
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'lab = "lab.commands.lab:register"' in pyproject and '"lab*"' in pyproject


MAX_MODULE_LINES = 500  # issue 14: modules stay small, split by job


def test_every_module_is_small():
    long = {name: n for name, path in _project_modules().items()
            if (n := len(path.read_text().splitlines())) >= MAX_MODULE_LINES}
    assert not long, f"modules of {MAX_MODULE_LINES} lines or more (split them by job): {long}"


def test_learn_reaches_lab_s_checkpoint_kinds_only_through_entry_points():
    """A policy with a controller state is a checkpoint kind that the package above registers
    (``fwuav.policy_kinds``, read by ``learn.checkpoint_kinds``): each entry point names a class in
    ``lab``, never one of the shipped layers, and no module of the shipped layers names the error
    integral's module or class (they know only the core's generic ``controller_state``)."""
    import tomllib

    kinds = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["fwuav.policy_kinds"]
    assert kinds == {"integral": "lab.error_integral:ErrorIntegral"}
    named = sorted(name for name, path in _project_modules().items() if name.split(".")[0] in LAYERS[:3]
                   for word in ("ErrorIntegral", "error_integral") if word in path.read_text())
    assert not named, f"shipped modules naming the error integral: {named}"
