"""The package layers: runtime.core <- runtime <- calib <- sharp_ref <- export, and nothing imports upwards.

Read from the source (every `import` and `from ... import`, at module level or inside a function), so a
lazy import cannot hide a cycle. The torch-free proof of the runtime at run time is
tests/test_runtime_torch_free.py; this is its static half, and it also covers the core's own imports.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.model_fixtures import ROOT

PACKAGES = ("runtime", "calib", "sharp_ref", "export")
# Each layer may import the ones before it, never the ones after.
LAYERS = ("runtime.core", "runtime", "calib", "sharp_ref", "export")
TORCH_SIDE = frozenset({"torch", "torchvision", "onnx", "onnxsim", "safetensors", "PIL"})


def layer_of(module: str) -> str | None:
    """The layer a dotted module name belongs to (None outside the project)."""
    if module == "runtime.core" or module.startswith("runtime.core."):
        return "runtime.core"
    top = module.split(".")[0]
    return top if top in PACKAGES else None


def imported_modules(path: Path) -> set[str]:
    """Every absolute module name a source file imports (relative imports resolved against its package)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            found.add(module)
            found.update(f"{module}.{a.name}" for a in node.names)  # `from runtime import core` is runtime.core
    return found


def layer_edges(files: list[Path]) -> dict[tuple[str, str], list[str]]:
    """(importing layer, imported layer) -> the files that make that edge, for edges between layers."""
    edges: dict[tuple[str, str], list[str]] = {}
    for f in files:
        src = layer_of(".".join(f.relative_to(ROOT).with_suffix("").parts))
        for module in imported_modules(f):
            dst = layer_of(module)
            if src and dst and dst != src:
                edges.setdefault((src, dst), []).append(str(f.relative_to(ROOT)))
    return edges


def upward_edges(edges: dict[tuple[str, str], list[str]]) -> list[str]:
    """Edges from a layer to a later one: each is a cycle waiting to happen (or already one)."""
    return [f"{a} imports {b} in {', '.join(sorted(set(files)))}"
            for (a, b), files in sorted(edges.items()) if LAYERS.index(b) > LAYERS.index(a)]


def find_cycle(edges: set[tuple[str, str]]) -> list[str] | None:
    """One cycle of the directed graph as a node list, or None."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (c := visit(m)):
                return c
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def project_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_no_layer_imports_a_later_one_and_no_cycles():
    edges = layer_edges(project_files())
    assert ("export", "sharp_ref") in edges and ("sharp_ref", "runtime.core") in edges  # the scan sees imports
    assert upward_edges(edges) == []
    assert find_cycle(set(edges)) is None


def test_runtime_and_its_core_never_import_the_torch_side():
    offenders = []
    for f in sorted((ROOT / "runtime").rglob("*.py")):
        for module in imported_modules(f):
            if module.split(".")[0] in TORCH_SIDE:
                offenders.append(f"{f.relative_to(ROOT)}: {module}")
    assert offenders == []


def test_the_checks_catch_an_upward_import_and_a_cycle(tmp_path, monkeypatch):
    """The scan would pass vacuously if it missed imports: a planted upward import and a cycle are found."""
    import tests.test_layers as T

    for pkg, text in (("runtime/core", "def f():\n    from runtime.models import PoseModel\n"),
                      ("runtime", "from calib import chessboard\n"), ("calib", "import runtime.core.facts\n")):
        (tmp_path / pkg).mkdir(parents=True, exist_ok=True)
        (tmp_path / pkg / "planted.py").write_text(text)
    monkeypatch.setattr(T, "ROOT", tmp_path)
    edges = layer_edges(sorted(tmp_path.rglob("*.py")))
    assert upward_edges(edges) == ["runtime imports calib in runtime/planted.py",
                                   "runtime.core imports runtime in runtime/core/planted.py"]
    cycle = find_cycle(set(edges))
    assert cycle is not None and cycle[0] == cycle[-1] and {"runtime", "calib", "runtime.core"} == set(cycle)


def test_no_source_module_is_over_about_400_lines():
    """One concept a module: a source module past ~400 lines is two concepts (tests are not counted)."""
    long = [f"{p.relative_to(ROOT)}: {n}" for p in project_files()
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > 420]
    assert long == []
