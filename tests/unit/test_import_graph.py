"""The import graph: no cycles; only the CLI imports it (and ``run/`` its commands); its views import no command.

Every ``import`` counts, also those inside functions (a lazy import hides a cycle
from Python, not from a reader). The graph is read with ``ast``, nothing is imported.
"""

import ast
from pathlib import Path

import uges_cli

ROOT = Path(uges_cli.__file__).parent
#: Modules allowed to import ``uges_cli.commands`` and ``uges_cli.cli``: the CLI layer itself.
CLI_LAYER = ("uges_cli.cli", "uges_cli.commands", "uges_cli.__main__")
#: Modules that run the commands' steps as tasks of a recipe (``uges run``): they may import a command, never the CLI.
STEP_RUNNERS = ("uges_cli.run",)
#: The CLI's views and its shared plumbing: they show what a command returns, so they import
#: neither a command definition nor ``uges_cli.commands``.
CLI_VIEWS = ("uges_cli.cli.views", "uges_cli.cli.grid_progress", "uges_cli.cli.support")


def in_cli_layer(name: str) -> bool:
    """The ``uges_cli.cli`` package and ``commands/``."""
    return any(name == m or name.startswith(m + ".") for m in CLI_LAYER)


def may_import(name: str, dep: str) -> bool:
    """Whether library module ``name`` may import ``dep`` of the CLI layer: a step runner may import a command."""
    runs_steps = any(name == m or name.startswith(m + ".") for m in STEP_RUNNERS)
    return runs_steps and dep.startswith("uges_cli.commands.")


def module_name(path: Path) -> str:
    parts = ("uges_cli", *path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in ROOT.rglob("*.py")}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The uges_cli modules ``name`` imports (``from pkg import sub`` counts as importing ``pkg.sub``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # import a.b.c of a function or class: the module a.b
                t = t.rpartition(".")[0]
            if t.startswith("uges_cli") and t != name:
                out.add(t)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(name, path, set(mods)) for name, path in mods.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_the_graph_reader_sees_a_cycle_and_a_lazy_import(tmp_path):
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    src = tmp_path / "mod.py"
    src.write_text("def f():\n    from uges_cli.envs import make\n    from .run.run_dir import RunDir\n")
    known = set(modules())
    assert imports_of("uges_cli.x", src, known) == {"uges_cli.envs.make", "uges_cli.run.run_dir"}


def test_no_import_cycle_among_uges_modules():
    found = cycles(graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_library_modules_do_not_import_the_cli():
    bad = [f"{name} imports {dep}" for name, deps in graph().items() for dep in sorted(deps)
           if in_cli_layer(dep) and not in_cli_layer(name) and not may_import(name, dep)]
    assert not bad, "; ".join(bad)


def test_cli_views_import_no_command():
    g = graph()
    assert set(CLI_VIEWS) <= set(g), "a view module was renamed: update CLI_VIEWS"
    bad = [f"{name} imports {dep}" for name in CLI_VIEWS for dep in sorted(g[name])
           if in_cli_layer(dep) and dep not in CLI_VIEWS]
    assert not bad, "; ".join(bad)
