"""The package's layering, read from its source (imports inside functions counted): no import
cycle, nothing low imports anything high, no private name crosses a module boundary, no function
takes more than 10 parameters. Each test lists what breaks its rule."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "mrviewer"
#: Packages and modules that the pre-processing and the readers must never import.
HIGH = ("mrviewer.cli", "mrviewer.render", "mrviewer.viewer", "mrviewer.reference")
LOW = ("mrviewer.reading", "mrviewer.preprocess")
MAX_PARAMETERS = 10


def _modules() -> dict[str, Path]:
    mods = {}
    for p in ROOT.rglob("*.py"):
        parts = ["mrviewer", *p.relative_to(ROOT).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


def _imports(name: str, path: Path):
    """(module, imported name or None) for every import in the file, relative ones resolved."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                yield mod, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None


def _graph():
    mods = _modules()
    graph = {m: set() for m in mods}
    for m, p in mods.items():
        for mod, name in _imports(m, p):
            for target in (mod, f"{mod}.{name}" if name else None):
                if target in mods and target != m:
                    graph[m].add(target)
    return graph


def test_no_import_cycle():
    graph, state, stack, cycles = _graph(), {}, [], []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                cycles.append(" -> ".join(stack[stack.index(v):] + [v]))
            elif v not in state:
                visit(v)
        stack.pop()
        state[u] = 2
    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, cycles


def test_reading_and_preprocess_import_nothing_higher():
    graph = _graph()
    bad = [f"{m} imports {t}" for m, targets in graph.items() if m.startswith(LOW)
           for t in targets if t.startswith(HIGH)]
    assert not bad, bad


def test_no_private_name_crosses_a_module():
    mods = _modules()
    bad = [f"{m} imports {name} from {mod}" for m, p in mods.items() for mod, name in _imports(m, p)
           if name and name.startswith("_") and not name.startswith("__") and mod != m and mod.startswith("mrviewer")]
    assert not bad, bad


def test_no_function_takes_more_than_ten_parameters():
    bad = []
    for m, p in _modules().items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
                names += [x.arg for x in (a.vararg, a.kwarg) if x is not None]
                n = len([x for x in names if x not in ("self", "cls", "ctx")])
                if n > MAX_PARAMETERS:
                    bad.append(f"{m}.{node.name}: {n}")
    assert not bad, bad
