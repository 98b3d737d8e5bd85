"""The house's import rules (README, Architecture): face -> flows -> run -> stages | sources | store | metrics -> core.

Read from the source with `ast` (nothing is imported): every `import scanfleet...` of every module, those
inside functions included, except the ones under `if TYPE_CHECKING:` (type-only, never run).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "scanfleet"

# layer -> the modules in it (a package prefix covers its submodules)
LAYERS = {
    "core": ("scanfleet", "scanfleet.errors", "scanfleet.geometry", "scanfleet.config", "scanfleet.configure",
             "scanfleet.variants", "scanfleet.schema", "scanfleet.frames", "scanfleet.limits",
             "scanfleet.determinism", "scanfleet.hashing"),
    "store": ("scanfleet.store",),
    "stages": ("scanfleet.stages", "scanfleet.models"),  # models: the packaged perception models the proposers run
    "sources": ("scanfleet.datasets",),
    "metrics": ("scanfleet.metrics", "scanfleet.segment_metrics", "scanfleet.plots", "scanfleet.activity"),
    "evaluation": ("scanfleet.evaluation",),
    "run": ("scanfleet.run",),
    "flows": ("scanfleet.flows", "scanfleet.inspect", "scanfleet.viewer"),
    "face": ("scanfleet.cli", "scanfleet.__main__"),
}

# layer -> the layers it may import (besides its own)
ALLOWED = {
    "core": set(),
    "store": {"core"},
    "stages": {"core"},
    "sources": {"core", "store"},  # a simulated source keys its frames on its code version
    "metrics": {"core", "stages"},  # the plots draw the stages' maps
    "evaluation": {"core", "store", "stages", "sources", "metrics"},  # a scene's observable GT, held-out views
    "run": {"core", "store", "stages", "sources", "metrics", "evaluation"},
    "flows": {"core", "store", "stages", "sources", "metrics", "evaluation", "run"},
    "face": {"core", "flows"},  # the CLI talks to the flows and the reading API (scanfleet.inspect)
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in ROOT.rglob("*.py")}


def layer_of(module: str) -> str:
    best = max((prefix for prefixes in LAYERS.values() for prefix in prefixes
                if module == prefix or module.startswith(prefix + ".")), key=len)
    return next(name for name, prefixes in LAYERS.items() if best in prefixes)


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return skip


def imports_of(module: str) -> set[str]:
    """The scanfleet modules `module` imports at run time (type-only imports left out)."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    skip = _type_checking_nodes(tree)
    found: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "scanfleet"}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.split(".")[0] == "scanfleet":
            for alias in node.names:  # `from scanfleet.stages import tsdf` imports the module scanfleet.stages.tsdf
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in MODULES else node.module)
    return {m for m in found if m in MODULES and m != module}


GRAPH = {m: imports_of(m) for m in MODULES}


def test_every_module_has_a_layer():
    assert all(layer_of(m) for m in MODULES)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_follow_the_layers(module):
    layer = layer_of(module)
    wrong = sorted(f"{dep} ({layer_of(dep)})" for dep in GRAPH[module]
                   if layer_of(dep) != layer and layer_of(dep) not in ALLOWED[layer])
    assert not wrong, f"{module} ({layer}) may import {sorted(ALLOWED[layer] | {layer})} only, but imports {wrong}"


def test_stages_never_import_the_wiring():
    assert not [m for m in MODULES if layer_of(m) == "stages" and any(layer_of(d) == "run" for d in GRAPH[m])]


def test_no_import_circle_among_scanfleet_modules():
    """Tarjan's strongly connected components of the run-time import graph: each must be a single module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for module in sorted(MODULES):
        if module not in index:
            visit(module)
    assert not circles, f"import circles: {circles}"


def test_the_checker_sees_imports_inside_functions_and_skips_type_only_ones():
    assert "scanfleet.stages.tsdf" not in GRAPH["scanfleet.limits"]  # under TYPE_CHECKING
    assert "scanfleet.stages.gaussians.ply" in GRAPH["scanfleet.run.pipeline"]  # inside a function
