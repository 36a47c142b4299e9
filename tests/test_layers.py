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

``baselines`` has two layers of its own: the controllers and identification (every module of
``baselines`` outside ``baselines.reports``) below the reports (``baselines.reports``). A
controller never imports a report; no module of baselines imports ``agents`` or torch; and the
reports reach mg_envs through public names only. *Public* means: no part of the dotted path
begins with an underscore (``mg_envs.evaluation.policies._label`` and ``mg_envs._x.y`` are
private, dunders such as ``mg_envs.__version__`` are not), whether the name is imported
(``from mg_envs.a import _b``, ``import mg_envs._a``) or reached as an attribute of an imported
mg_envs module (``import mg_envs.evaluation as ev; ev._thing``).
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


def forbidden_imports(root: Path, package: str, forbidden: set[str]) -> dict[str, list[str]]:
    """module -> the top-level packages of ``forbidden`` it imports (at any depth), for the
    modules of ``package`` under ``root`` that import any."""
    out = {}
    for name, path in modules_of(root, package).items():
        bad = sorted({imported.split(".")[0] for imported, _ in imports_of(name, path)} & forbidden)
        if bad:
            out[name] = bad
    return out


def test_mg_envs_imports_no_policy_package_and_no_torch_and_baselines_no_torch():
    assert forbidden_imports(REPO, "mg_envs", {"baselines", "agents", "torch", "stable_baselines3"}) == {}
    assert forbidden_imports(REPO, "baselines", {"torch", "stable_baselines3", "agents"}) == {}


# ------------------------------------------------------------------ baselines: controllers below reports
BASELINE_LAYERS = ("controllers", "reports")
BASELINE_PLACES = {"baselines": "controllers", "baselines.reports": "reports"}
BASELINES = arrows(REPO, "baselines")


def _private(dotted: str) -> bool:
    return any(part.startswith("_") and not (part.startswith("__") and part.endswith("__"))
               for part in dotted.split("."))


def private_uses(name: str, path: Path, package: str = "mg_envs") -> list[str]:
    """``module:line -> dotted`` for every private name of ``package`` the file imports or reaches
    as an attribute of a module it imported from ``package``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    bad = [f"{name}:{line} -> {dotted}" for dotted, line in imports_of(name, path)
           if dotted.split(".")[0] == package and _private(dotted)]
    bound = {}  # local name -> the dotted name of package it stands for
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == package:
                    bound[alias.asname or package] = alias.name if alias.asname else package
        elif isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").split(".")[0] == package:
            for alias in node.names:
                bound[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            chain, value = [node.attr], node.value
            while isinstance(value, ast.Attribute):
                chain.insert(0, value.attr)
                value = value.value
            if isinstance(value, ast.Name) and value.id in bound and _private(".".join(chain)):
                bad.append(f"{name}:{node.lineno} -> {bound[value.id]}.{'.'.join(chain)}")
    return sorted(set(bad))


def test_every_module_of_baselines_is_a_controller_or_a_report():
    assert {layer_of(m, BASELINE_PLACES) for m in BASELINES} == set(BASELINE_LAYERS)
    assert "baselines.reports.paper" in BASELINES and "baselines.koopman_dmpc" in BASELINES


def test_no_controller_or_identification_module_imports_a_report():
    assert upward_arrows(BASELINES, BASELINE_PLACES, BASELINE_LAYERS) == []


def test_no_modules_of_baselines_import_each_other_in_a_circle():
    assert circles(BASELINES) == []


def test_the_reports_reach_mg_envs_through_public_names_only():
    reports = {m: p for m, p in modules_of(REPO, "baselines").items() if layer_of(m, BASELINE_PLACES) == "reports"}
    assert len(reports) >= 5
    assert [bad for m, p in reports.items() for bad in private_uses(m, p)] == []


def test_the_reports_are_the_entry_points_of_mg_envs_reports():
    text = (REPO / "pyproject.toml").read_text()
    block = text.split('[project.entry-points."mg_envs.reports"]', 1)[1].split("\n[", 1)[0]
    targets = dict(line.replace('"', "").split(" = ") for line in block.strip().splitlines())
    assert sorted(targets) == ["faults", "grids", "paper"]
    assert all(t.startswith("baselines.reports.") for t in targets.values()), targets


def test_baselines_says_its_one_job_and_what_it_may_import():
    for package in ("baselines", "baselines/reports"):
        doc = ast.get_docstring(ast.parse((REPO / package / "__init__.py").read_text())) or ""
        assert doc.startswith(package.replace("/", ".") + ": "), package
        assert "One job:" in doc and "May import" in doc and "tests/test_layers.py" in doc, package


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


def test_the_checker_finds_a_controller_importing_a_report_and_private_names_in_a_report(tmp_path):
    _fake_package(tmp_path, {
        "__init__.py": "", "reports/__init__.py": "",
        "ctrl.py": "import numpy\n\n\ndef f():\n    from fake.reports import paper\n    return paper\n",
        "reports/paper.py": ("from fake import ctrl\n"
                             "from mg_envs.evaluation.policies import _label, resolve_policy\n"
                             "import mg_envs.evaluation as ev\n"
                             "import mg_envs._hidden.x\n"
                             "from mg_envs import __version__, policy\n"
                             "\n\ndef g():\n"
                             "    return ev.policies._checkpoint_source, ev.resolve_policy, policy._y, policy.rollout\n"),
        "reports/clean.py": "from mg_envs.evaluation import RunSpec\nimport mg_envs.policy\nx = mg_envs.policy.rollout\n",
    })
    places = {"fake": "controllers", "fake.reports": "reports"}
    graph = arrows(tmp_path, "fake")
    assert upward_arrows(graph, places, BASELINE_LAYERS) == [
        "fake.ctrl:5 -> fake.reports.paper (layer controllers imports layer reports)"]
    assert private_uses("fake.reports.paper", tmp_path / "fake" / "reports" / "paper.py") == [
        "fake.reports.paper:2 -> mg_envs.evaluation.policies._label",
        "fake.reports.paper:4 -> mg_envs._hidden.x",
        "fake.reports.paper:9 -> mg_envs.evaluation.policies._checkpoint_source",
        "fake.reports.paper:9 -> mg_envs.policy._y",
    ]
    assert private_uses("fake.reports.clean", tmp_path / "fake" / "reports" / "clean.py") == []


def test_the_checker_finds_a_planted_import_of_agents_or_torch_at_any_depth(tmp_path):
    _fake_package(tmp_path, {
        "__init__.py": "", "reports/__init__.py": "",
        "ctrl.py": "import numpy\n\n\nclass A:\n    def f(self):\n        import torch.nn\n        return torch\n",
        "reports/r.py": "if True:\n    from agents.train import TrainArgs\n",
        "clean.py": "import numpy as np\nfrom fake import ctrl\n",
    })
    assert forbidden_imports(tmp_path, "fake", {"torch", "agents"}) == {"fake.ctrl": ["torch"],
                                                                       "fake.reports.r": ["agents"]}


if __name__ == "__main__":  # the layer of every module and what it imports
    for module in sorted(GRAPH, key=lambda m: (LAYERS.index(layer_of(m, PLACES)), m)):
        deps = sorted({dst for dst, _ in GRAPH[module]})
        print(f"{layer_of(module, PLACES):<10} {module}" + (f" -> {', '.join(deps)}" if deps else ""))
    sys.exit(pytest.main([__file__, "-q"]))
