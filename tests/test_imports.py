"""The suite's import graph: no cycle anywhere, and every package depends only on the layers below it.

Every import is counted, at module level and inside functions alike (an
import hidden in a function is a dependency all the same); only imports under
``if TYPE_CHECKING:`` are not, since they never run.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mocap", "detect", "calib", "datasets", "triangulate", "eval", "studio")

# What each package may import of the suite (docs/conventions.md, "Layers").
ALLOWED = {
    "mocap": set(),
    "detect": {"mocap"},
    "calib": {"mocap", "detect"},
    "datasets": {"mocap", "calib"},
    "triangulate": {"mocap", "calib", "detect"},
    "eval": {"mocap", "calib", "detect", "triangulate", "datasets"},
    "studio": {"mocap", "calib", "detect", "triangulate", "eval", "datasets"},
}


def _modules() -> dict[str, Path | None]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
        for path in (ROOT / pkg).rglob("*.c"):  # compiled kernels: modules that import nothing
            out[".".join(path.relative_to(ROOT).with_suffix("").parts)] = None
    return out


MODULES = _modules()


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                lines.update(range(sub.lineno, (sub.end_lineno or sub.lineno) + 1))
    return lines


def _resolve(name: str) -> str | None:
    """The suite module an imported name refers to (the longest module prefix)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in MODULES:
            return cand
    return None


def _imports(module: str) -> set[str]:
    path = MODULES[module]
    if path is None:
        return set()
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = _type_checking_lines(tree)
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package
                pkg = module.split(".") if is_pkg else module.split(".")[:-1]
                pkg = pkg[:len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            # "from pkg import sub" imports the submodule pkg.sub where there is one
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for n in names:
            target = _resolve(n)
            if target is not None and target != module:
                out.add(target)
    return out


GRAPH = {m: _imports(m) for m in MODULES}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_is_read():
    assert "studio.cli" in GRAPH and "triangulate.correspond" in GRAPH["triangulate"]
    assert "mocap.errors" in GRAPH["calib.errors"]
    # A function-local import counts: studio.runs imports studio.recording inside a function.
    assert "studio.recording" in GRAPH["studio.runs"]


def test_no_import_cycle():
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_cycle_finder_finds_one():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.parametrize("package", PACKAGES)
def test_layers(package):
    bad = sorted((m, t) for m, targets in GRAPH.items() if m.split(".")[0] == package
                 for t in targets if t.split(".")[0] != package
                 and t.split(".")[0] not in ALLOWED[package])
    assert not bad, f"{package} imports what its layer may not: {bad}"
