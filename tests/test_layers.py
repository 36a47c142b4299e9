"""The layers of mg_envs run one way and no modules import each other in a circle.

Layers, from the bottom up (a module may import its own layer and the layers below it)::

    base        mg_envs.errors, mg_envs.validate
    grids       mg_envs.grids           (and the face mg_envs.grid, mg_envs.grid_convert)
    scenarios   mg_envs.scenarios       (and the package's face, mg_envs/__init__.py)
    sim         mg_envs.sim
    envs        mg_envs.envs            (and the face mg_envs.microgrid_v0)
    policy      mg_envs.policy
    evaluation  mg_envs.evaluation

The imports are read from the source (``ast``): at module level and inside functions, classes and
``if`` blocks alike, so a lazy import counts as much as any other. ``from P import name`` is an
arrow to the module ``P.name`` when there is one, else to ``P``; the package a module sits in,
which Python imports first, is not an arrow. The thin public faces (``mg_envs.grid``,
``mg_envs.grid_convert``, ``mg_envs.microgrid_v0``) hand names on to users: no module of mg_envs
imports them. Run ``python tests/test_layers.py`` to print every module with its layer and arrows.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("base", "grids", "scenarios", "sim", "envs", "policy", "evaluation")
#: Module, or package with everything under it, -> layer (the longest name that matches wins).
PLACES = {
    "mg_envs.errors": "base", "mg_envs.validate": "base",
    "mg_envs.grids": "grids", "mg_envs.grid": "grids", "mg_envs.grid_convert": "grids",
    "mg_envs": "scenarios", "mg_envs.scenarios": "scenarios",
    "mg_envs.sim": "sim",
    "mg_envs.envs": "envs", "mg_envs.microgrid_v0": "envs",
    "mg_envs.policy": "policy",
    "mg_envs.evaluation": "evaluation",
}
#: Thin public modules: users import them, mg_envs itself never does.
FACES = ("mg_envs.grid", "mg_envs.grid_convert", "mg_envs.microgrid_v0")
SUBPACKAGES = ("grids", "scenarios", "sim", "envs", "policy", "evaluation")


# ------------------------------------------------------------------ the checker
def modules_of(root: Path, package: str) -> dict[str, Path]:
    """Every module of ``package`` (a folder under ``root``) by its dotted name."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def imports_of(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported module name, line) of every import statement in the file, at any depth."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            found += [(f"{module}.{alias.name}", node.lineno) for alias in node.names]
    return found


def arrows(root: Path, package: str) -> dict[str, list[tuple[str, int]]]:
    """module -> [(module of the package it imports, line)]: each import resolved to the longest
    module name of the package it starts with (``from P import f`` is an arrow to ``P``)."""
    mods = modules_of(root, package)
    out = {}
    for name, path in mods.items():
        targets = []
        for imported, line in imports_of(name, path):
            parts = imported.split(".")
            for k in range(len(parts), 0, -1):
                candidate = ".".join(parts[:k])
                if candidate in mods:
                    if candidate != name:
                        targets.append((candidate, line))
                    break
        out[name] = targets
    return out


def layer_of(module: str, places: dict[str, str]) -> str | None:
    parts = module.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in places:
            return places[".".join(parts[:k])]
    return None


def upward_arrows(graph: dict, places: dict[str, str], layers: tuple[str, ...]) -> list[str]:
    """``A:line -> B (layer a < layer b)`` for every import that runs up the layer order."""
    rank = {layer: k for k, layer in enumerate(layers)}
    bad = []
    for src, targets in graph.items():
        for dst, line in targets:
            a, b = layer_of(src, places), layer_of(dst, places)
            if rank[b] > rank[a]:
                bad.append(f"{src}:{line} -> {dst} (layer {a} imports layer {b})")
    return bad


def circles(graph: dict) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):  # iterative enough for a package: recursion depth is the import depth
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w, _ in graph.get(v, ()):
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
    return sorted(out)


# ------------------------------------------------------------------ mg_envs
GRAPH = arrows(REPO, "mg_envs")


def test_every_module_of_mg_envs_has_a_layer():
    assert sorted(m for m in GRAPH if layer_of(m, PLACES) is None) == []
    assert {layer_of(m, PLACES) for m in GRAPH} == set(LAYERS)


def test_no_import_runs_back_up_the_layer_order():
    assert upward_arrows(GRAPH, PLACES, LAYERS) == []


def test_no_modules_of_mg_envs_import_each_other_in_a_circle():
    assert circles(GRAPH) == []


def test_the_public_faces_are_imported_by_users_only():
    into = [f"{src}:{line} -> {dst}" for src, targets in GRAPH.items() for dst, line in targets if dst in FACES]
    assert into == []


def test_every_subpackage_says_its_one_job_and_what_it_may_import():
    for sub in SUBPACKAGES:
        doc = ast.get_docstring(ast.parse((REPO / "mg_envs" / sub / "__init__.py").read_text())) or ""
        assert doc.startswith(f"mg_envs.{sub}: "), sub
        assert "One job:" in doc and "May import" in doc and "tests/test_layers.py" in doc, sub


def _top_level_imports(package: str) -> dict[str, list[str]]:
    """module -> the top-level names it imports (at any depth)."""
    out = {}
    for name, path in modules_of(REPO, package).items():
        out[name] = sorted({imported.split(".")[0] for imported, _ in imports_of(name, path)})
    return out


def test_mg_envs_imports_no_policy_package_and_no_torch_and_baselines_no_torch():
    policy_side = {"baselines", "agents", "torch", "stable_baselines3"}
    assert {m: sorted(set(names) & policy_side) for m, names in _top_level_imports("mg_envs").items()
            if set(names) & policy_side} == {}
    assert {m: sorted(set(names) & {"torch", "stable_baselines3", "agents"})
            for m, names in _top_level_imports("baselines").items()
            if set(names) & {"torch", "stable_baselines3", "agents"}} == {}


# ------------------------------------------------------------------ the checker catches what it should
def _fake_package(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / "fake" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


FAKE_PLACES = {"fake": "low", "fake.low": "low", "fake.high": "high"}
FAKE_LAYERS = ("low", "high")


def test_the_checker_finds_a_planted_upward_import_even_inside_a_function(tmp_path):
    _fake_package(tmp_path, {
        "__init__.py": "", "low/__init__.py": "", "high/__init__.py": "",
        "low/a.py": "import numpy\n\n\ndef f():\n    from fake.high.b import g\n    return g\n",
        "high/b.py": "from fake.low import a\n\n\ndef g():\n    return a\n",
    })
    graph = arrows(tmp_path, "fake")
    assert graph["fake.high.b"] == [("fake.low.a", 1)]  # "from P import module" is that module
    assert upward_arrows(graph, FAKE_PLACES, FAKE_LAYERS) == [
        "fake.low.a:5 -> fake.high.b (layer low imports layer high)"]
    assert circles(graph) == [["fake.high.b", "fake.low.a"]]


def test_the_checker_finds_a_planted_circle_within_one_layer_through_relative_imports(tmp_path):
    _fake_package(tmp_path, {
        "__init__.py": "", "low/__init__.py": "", "high/__init__.py": "",
        "low/a.py": "from .b import x\n",
        "low/b.py": "from . import c\nx = 1\n",
        "low/c.py": "from fake.low.a import x\n",
        "high/d.py": "from fake.low.a import x\n",  # down: fine
    })
    graph = arrows(tmp_path, "fake")
    assert upward_arrows(graph, FAKE_PLACES, FAKE_LAYERS) == []
    assert circles(graph) == [["fake.low.a", "fake.low.b", "fake.low.c"]]


def test_the_checker_passes_a_clean_fake_package_and_ignores_the_parent_package(tmp_path):
    _fake_package(tmp_path, {
        "__init__.py": "from fake.low.a import x\n",
        "low/__init__.py": "", "high/__init__.py": "",
        "low/a.py": "x = 1\n",
        "high/b.py": "import fake.low.a\nfrom fake import low\n",
    })
    graph = arrows(tmp_path, "fake")
    assert sorted(graph["fake.high.b"]) == [("fake.low", 2), ("fake.low.a", 1)]
    assert upward_arrows(graph, FAKE_PLACES, FAKE_LAYERS) == [] and circles(graph) == []


if __name__ == "__main__":  # the layer of every module and what it imports
    for module in sorted(GRAPH, key=lambda m: (LAYERS.index(layer_of(m, PLACES)), m)):
        deps = sorted({dst for dst, _ in GRAPH[module]})
        print(f"{layer_of(module, PLACES):<10} {module}" + (f" -> {', '.join(deps)}" if deps else ""))
    sys.exit(pytest.main([__file__, "-q"]))
