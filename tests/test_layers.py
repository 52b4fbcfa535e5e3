"""The house's rules, read from the source with `ast`: imports point only downwards through the layers of
docs/architecture.md, no import circles (module-level and function-level imports both count), no
underscore-private name imported across modules, and docs/architecture.md names every folder there is."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# source folder -> the package it installs as (pyproject's package-dir)
ROOTS = {"gridnerf": "gridnerf", "kernels": "gridnerf.kernels", "viz": "gridnerf.viz"}

# Lowest first. A module may import from its own layer or any below it, never from above.
# Entries are module names or package prefixes (a package stands for every module inside it).
LAYERS: list[tuple[str, ...]] = [
    ("gridnerf.errors", "gridnerf.types", "gridnerf.occupancy_rule", "gridnerf.files", "gridnerf.kernels"),
    ("gridnerf.config", "gridnerf.rays", "gridnerf.sampling", "gridnerf.metrics", "gridnerf.progress",
     "gridnerf.distortion", "gridnerf.resources", "gridnerf.images", "gridnerf.contraction"),
    ("gridnerf.config_rules", "gridnerf.configfile", "gridnerf.footprint"),
    ("gridnerf.twins",),
    ("gridnerf.ops",),
    ("gridnerf.data",),
    ("gridnerf.field", "gridnerf.field_multires", "gridnerf.occupancy", "gridnerf.density_grid",
     "gridnerf.grid_adam", "gridnerf.render", "gridnerf.reference", "gridnerf.nerf", "gridnerf.marching",
     "gridnerf.spaces"),
    ("gridnerf.visibility", "gridnerf.relight", "gridnerf.export", "gridnerf.scenes"),
    ("gridnerf.checkpoint", "gridnerf.rundir", "gridnerf.step_graph"),
    ("gridnerf.train",),
    ("gridnerf.distributed", "gridnerf.bench", "gridnerf.bench_methods", "gridnerf.bench_report",
     "gridnerf.bench_merge", "gridnerf.viewer"),
    ("gridnerf.cli", "gridnerf.viz", "gridnerf.__main__", "gridnerf"),
]


def source_modules() -> dict[str, Path]:
    mods = {}
    for folder, package in ROOTS.items():
        root = REPO / folder
        for f in root.rglob("*.py"):
            parts = f.relative_to(root).with_suffix("").parts
            name = ".".join((package,) + parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


def layer_of(module: str) -> int:
    best, best_len = None, -1
    for rank, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and len(n) > best_len and n != "gridnerf":
                best, best_len = rank, len(n)
    if best is None and module == "gridnerf":
        return len(LAYERS) - 1
    return best


def imports(mods: dict[str, Path]):
    """(importer, imported module, imported names, line) for every import of a gridnerf module."""
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    yield m, (sub if sub in mods else base), a.name, node.lineno
            elif isinstance(node, ast.Import):
                for a in node.names:
                    yield m, a.name, None, node.lineno


def internal_edges():
    mods = source_modules()
    return mods, [(a, b, name, line) for a, b, name, line in imports(mods) if b in mods and b != a]


def test_every_module_has_a_layer():
    mods, _ = internal_edges()
    missing = sorted(m for m in mods if layer_of(m) is None)
    assert not missing, f"add these modules to LAYERS (and docs/architecture.md): {missing}"


def test_imports_point_downwards():
    _, edges = internal_edges()
    upward = sorted({f"{a}:{line} imports {b} (layer {layer_of(b)} above {layer_of(a)})"
                     for a, b, _, line in edges
                     if layer_of(a) is not None and layer_of(b) is not None and layer_of(b) > layer_of(a)})
    assert not upward, "\n".join(upward)


def strongly_connected(nodes, edges):
    """Tarjan's components of size > 1."""
    graph = {n: set() for n in nodes}
    for a, b in edges:
        graph[a].add(b)
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for n in nodes:
        if n not in index:
            visit(n)
    return out


def test_no_import_circles():
    mods, edges = internal_edges()
    # a package's __init__ re-exporting its own modules is not a circle of the house: leave those edges out
    pairs = [(a, b) for a, b, _, _ in edges if not b.startswith(a + ".")]
    circles = strongly_connected(list(mods), pairs)
    assert not circles, "import circles: " + "; ".join(" <-> ".join(c) for c in circles)


def test_strongly_connected_finds_a_circle():
    """The circle finder itself can fail: a known circle is found, a chain is not."""
    assert strongly_connected("abc", [("a", "b"), ("b", "c"), ("c", "a")]) == [["a", "b", "c"]]
    assert strongly_connected("abc", [("a", "b"), ("b", "c")]) == []


def test_no_private_names_across_modules():
    _, edges = internal_edges()
    private = sorted(f"{a}:{line} imports {name} from {b}" for a, b, name, line in edges
                     if name and name.startswith("_") and not name.startswith("__"))
    assert not private, "\n".join(private)


def architecture_folders() -> set[str]:
    text = (REPO / "docs" / "architecture.md").read_text()
    return {m.rstrip("/") for m in re.findall(r"`((?:[\w.]+/)+)`", text)}


def tree_folders() -> set[str]:
    out = {"kernels", "viz", "tests", "configs", "benchmarks", "docs", "gridnerf"}
    for f in (REPO / "gridnerf").rglob("__init__.py"):
        out.add(str(f.parent.relative_to(REPO)))
    out.update(str(d.relative_to(REPO)) for d in (REPO / "tests").iterdir() if d.is_dir() and (d / "conftest.py").exists())
    return out


def test_architecture_doc_matches_the_tree():
    if not (REPO / "docs" / "architecture.md").exists():
        pytest.fail("docs/architecture.md is missing")
    named, present = architecture_folders(), tree_folders()
    assert not named - present, f"docs/architecture.md names folders that do not exist: {sorted(named - present)}"
    assert not present - named, f"folders missing from docs/architecture.md: {sorted(present - named)}"
