"""Every dotted ``mg_envs.``/``baselines.``/``agents.`` name the README and docs mention resolves.

Modules move (the layout by concept); a doc that names a module or a symbol at an old path misleads
the reader who types it. This test imports each named module and follows the rest of the name as
attributes, so a stale path fails here with the file that names it.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NAME = re.compile(r"(?<![\w./-])((?:mg_envs|baselines|agents)(?:\.[A-Za-z_][A-Za-z0-9_]*)+)")
# optional stacks: a name under them is checked only where they are installed
OPTIONAL = {"agents.benchmarl_task": "benchmarl"}
# entry-point groups (pyproject.toml), named like modules but not modules
GROUPS = set(re.findall(r'^\[project\.entry-points\."([^"]+)"\]', (ROOT / "pyproject.toml").read_text(), re.M))


def _names() -> list[tuple[str, str]]:
    found = set()
    for doc in DOCS:
        for match in NAME.finditer(doc.read_text(encoding="utf-8")):
            name = match.group(1).rstrip(".")
            if name in GROUPS or name.endswith((".py", ".json", ".md", ".npz", ".zip", ".csv", ".txt")):
                continue
            found.add((doc.relative_to(ROOT).as_posix(), name))
    return sorted(found)


def _resolve(name: str) -> None:
    parts = name.split(".")
    module, rest = None, []
    for i in range(len(parts), 0, -1):
        try:
            module = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError as err:
            if err.name is not None and not ".".join(parts[:i]).startswith(err.name):
                raise  # the module exists but needs something missing: not a stale name
            continue
        rest = parts[i:]
        break
    assert module is not None, f"no module in {name!r}"
    obj = module
    for attr in rest:
        assert hasattr(obj, attr), f"{name!r}: {type(obj).__name__} {getattr(obj, '__name__', obj)!r} has no {attr!r}"
        obj = getattr(obj, attr)


def test_the_docs_name_something():
    assert len(_names()) > 50


@pytest.mark.parametrize(("doc", "name"), _names())
def test_a_named_module_or_symbol_exists(doc, name):
    for prefix, dist in OPTIONAL.items():
        if name.startswith(prefix):
            pytest.importorskip(dist)
    try:
        _resolve(name)
    except ModuleNotFoundError as err:  # an optional dependency of the named module
        pytest.skip(f"{name} needs {err.name}")
