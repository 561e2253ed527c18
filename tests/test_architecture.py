"""The package's shape: small classes and modules, public interfaces between modules, no import loop.

Walks the source of `lerobot_ragdiff` and the environment packages under `envs/` with `ast` (nothing is
imported), so it runs in well under a second.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_CLASS_LINES = 300
MAX_MODULE_LINES = 600
# Modules that are mostly declarative data (a table per task), to which the module size does not apply.
DATA_MODULES = {"lerobot_ragdiff.bench.tasks"}


def _package_roots() -> list[tuple[Path, Path]]:
    """(folder holding the package, package folder) for lerobot_ragdiff and each env package."""
    envs = ROOT / "envs"
    roots = [(ROOT, ROOT / "lerobot_ragdiff")]
    roots += [(envs, p) for p in sorted(envs.iterdir()) if (p / "__init__.py").is_file()]
    return roots


def _modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the project's packages."""
    modules = {}
    for base, package in _package_roots():
        for path in sorted(package.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


MODULES = _modules()
TREES = {name: ast.parse(path.read_text(), str(path)) for name, path in MODULES.items()}


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _absolute(module: str, node: ast.ImportFrom) -> str:
    """The absolute module an ImportFrom in `module` names."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if _is_package(module) else module.split(".")[:-1]
    package = package[: len(package) - (node.level - 1)]
    return ".".join(package + ([node.module] if node.module else []))


def _imports(module: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) for every import of `module`, at any depth (an
    import inside a function still runs, so it still closes a loop)."""
    found = []
    for node in ast.walk(TREES[module]):
        if isinstance(node, ast.Import):
            found += [(alias.name, None, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(module, node)
            found += [(source, alias.name, node.lineno) for alias in node.names]
    return found


def _project_edges(module: str) -> set[str]:
    """The project modules `module` imports: `from pkg import sub` counts as importing pkg.sub."""
    edges = set()
    for source, name, _ in _imports(module):
        if name is not None and f"{source}.{name}" in MODULES:
            edges.add(f"{source}.{name}")
        elif source in MODULES:
            edges.add(source)
    edges.discard(module)
    return edges


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def test_the_walk_sees_the_packages():
    assert {"lerobot_ragdiff.modeling_ragdiff", "lerobot_ragdiff.memory.store", "gym_caregiving",
            "gym_pusht_constrained"} <= MODULES.keys()


def test_no_class_is_over_300_lines():
    long = [f"{name}.{node.name}: {node.end_lineno - node.lineno + 1} lines"
            for name, tree in TREES.items() for node in ast.walk(tree)
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > MAX_CLASS_LINES]
    assert not long, long


def test_no_module_is_over_600_lines():
    long = [f"{name}: {n} lines" for name, path in MODULES.items()
            if name not in DATA_MODULES and (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not long, long


def test_no_module_uses_another_modules_private_names():
    """Neither `from m import _name` nor `m._name` where m is another module (the project's or a library's)."""
    found = []
    for module, tree in TREES.items():
        for source, name, line in _imports(module):
            if name is not None and _private(name) and source != module:
                found.append(f"{module}:{line} imports {source}.{name}")
        bound = set()  # names bound to modules: `import a.b as m`, `from a import b` where a.b is a module
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                bound |= {alias.asname or alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                source = _absolute(module, node)
                bound |= {alias.asname or alias.name for alias in node.names if f"{source}.{alias.name}" in MODULES}
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name) \
                    and node.value.id in bound:
                found.append(f"{module}:{node.lineno} uses {node.value.id}.{node.attr}")
    assert not found, found


def test_no_import_loop():
    graph = {module: _project_edges(module) for module in MODULES}
    assert not _cycles(graph), _cycles(graph)


def _folder(module: str) -> str:
    """A module's node in the folder graph: a subpackage (`lerobot_ragdiff.memory`) stands for all its modules."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 2 else module


def test_no_import_loop_between_folders():
    """A subpackage taken as one node: no module outside it both uses it and is used by it."""
    graph: dict[str, set[str]] = {}
    for module in MODULES:
        node = _folder(module)
        graph.setdefault(node, set()).update(_folder(m) for m in _project_edges(module) if _folder(m) != node)
    assert not _cycles(graph), _cycles(graph)


@pytest.mark.parametrize("graph, loops", [
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [["a", "b", "c"]]),
    ({"a": {"b"}, "b": set(), "c": {"b"}}, []),
])
def test_loop_finder(graph, loops):
    assert _cycles(graph) == loops
