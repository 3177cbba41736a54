"""The house rules, checked: imports point one way (no cycles), no private name crosses a module, small modules."""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "datagen"
# Lower layers never import higher ones. A module's layer is its first matching prefix.
LAYERS = [
    ("base", ("datagen", "datagen.geometry", "datagen.storage", "datagen.cameras", "datagen.runtime.seeding",
              "datagen.runtime.progress")),
    ("runtime", ("datagen.runtime",)),  # the output lock and the executor of work units
    ("shards", ("datagen.shards",)),
    ("sources", ("datagen.sources",)),
    ("views", ("datagen.views",)),
    ("pairs", ("datagen.pairs",)),
    ("loader", ("datagen.loader",)),
    ("model", ("datagen.model",)),
    ("training", ("datagen.training",)),
    ("pipelines", ("datagen.pipelines",)),
    ("cli", ("datagen.cli", "datagen.__main__")),
]
MAX_LINES = 400


def _module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _imports(path: Path):
    """(imported module, names) for every `import`/`from ... import` anywhere in the file."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.startswith("datagen"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                yield (sub if sub in MODULES else node.module), alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("datagen"):
                    yield alias.name, None


def _layer(name: str) -> int:
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    assert best is not None, f"{name}: not in any layer of tests/test_layout.py"
    return best[0]


def _graph():
    return {m: {dep for dep, _ in _imports(p) if dep in MODULES and dep != m} for m, p in MODULES.items()}


def test_no_import_cycle():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in sorted(graph[m]):
            if d.startswith(m + "."):  # a package importing its own submodules to re-export them
                continue
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_imports_point_down_the_pipeline():
    bad = [f"{m} ({LAYERS[_layer(m)][0]}) imports {d} ({LAYERS[_layer(d)][0]})"
           for m, deps in _graph().items() for d in deps if _layer(d) > _layer(m)]
    assert not bad, "\n".join(bad)


def test_no_private_name_crosses_modules():
    bad = [f"{m} imports {name} from {dep}" for m, p in MODULES.items() for dep, name in _imports(p)
           if name and name.startswith("_") and not name.startswith("__") and dep != m]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_module_is_a_few_screens(name):
    n = len(MODULES[name].read_text().splitlines())
    assert n <= MAX_LINES, f"{MODULES[name]}: {n} lines (split it: at most {MAX_LINES})"


def test_the_graph_is_not_empty():
    """Guards the checks above against passing on a graph that lost its edges."""
    assert _layer("datagen.shards.tar") < _layer("datagen.views.render")
    assert "datagen.shards.tar" in _graph()["datagen.views.render"]
