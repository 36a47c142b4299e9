"""Write every generated block of README.md and docs/ from the results files, or check them.

A generated block is the text between ``<!-- generated:KEY -->`` and ``<!-- /generated -->``;
:data:`BLOCKS` lists every one: the page, the key, the results files it is written from and the
function that writes it. Every measured figure of README.md and docs/ sits in such a block
(``tests/test_hand_typed_figures.py`` checks that none is typed outside one), so rerunning the
benchmarks and then this script regenerates every figure::

    PYTHONPATH=. python benchmarks/update_docs.py            # rewrite every block
    PYTHONPATH=. python benchmarks/update_docs.py --check    # write nothing; exit 1 if a page is stale
    PYTHONPATH=. python benchmarks/update_docs.py --list     # the blocks and their results files
    PYTHONPATH=. python benchmarks/update_docs.py --only controller-timing,scale-headline

``benchmarks/run_all.py`` runs every benchmark first, then this. docs/results.md is rewritten
whole by ``mg-eval reproduce``; the controller-timing block is appended to it when
``reproduce`` has removed it. The blocks' writers live beside their benchmarks
(``envs_docs.py``, ``baselines_docs.py``, ``bench_dmpc.py``, ``bench_policies.py``,
``make_scale_figures.py``, ``bench_soak.py``, ``bench_rllib.py``, ``marl_docs.py``, ``agents_results.py``,
``bench_scale.py``, ``training_docs.py``, ``bench_imitation.py``, ``bench_rk4.py``, ``bench_grid_character.py``,
``grid_agents.py``, ``bench_vf.py``, ``bench_defaults.py``); the controller comparison's is ``controllers_docs.py``; this file holds only
the registry. Figures (PNG) are drawn by the benchmark scripts, not here.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import baselines_docs, envs_docs  # noqa: E402  (neither imports the package)
from benchmarks.controllers_docs import timing_markdown  # noqa: E402
from benchmarks.docs_text import held_to_text  # noqa: E402,F401  (re-exported for the generators)

END = "<!-- /generated -->"
TIMING, SUMMARY = "controller-timing", "reproduce-summary"
RESULTS_SECTION = "## Every controller in one process: time per step and closed-loop cost"
#: results file of each source name (paths relative to the repository root)
SOURCES = {
    "controllers": "benchmarks/results_controllers.json", "reproduce": "docs/results/results.json",
    "envs": "benchmarks/results_envs.json", "scale": "benchmarks/results_scale.json",
    "dmpc": "benchmarks/results_dmpc.json", "policies": "benchmarks/results_policies.json",
    "scale_controllers": "benchmarks/results_scale_controllers.json", "soak": "benchmarks/results_soak.json",
    "rllib": "benchmarks/results_rllib.json", "training": "benchmarks/results_training.json",
    "agents": "benchmarks/results_agents.json", "baselines": "benchmarks/results_baselines.json",
    "ci": "benchmarks/results_ci.json", "first_call": "benchmarks/results_first_call.json",
    "marl": "benchmarks/results_marl.json",
    "imitation": "benchmarks/results_imitation.json", "grid_agents": "benchmarks/results_grid_agents.json",
    "rk4": "benchmarks/results_rk4.json",
    "grid_character": "benchmarks/results_grid_character.json",
    "vf": "benchmarks/results_vf.json",
    "defaults": "benchmarks/results_defaults.json",
}


def replace_block(text: str, key: str, lines: list[str], source: str) -> str:
    """``text`` with the block of ``key`` replaced by ``lines``; ValueError naming the file if absent."""
    start = f"<!-- generated:{key} -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(END), re.S)
    if len(pattern.findall(text)) != 1:
        raise ValueError(f"{source}: expected exactly one {start} ... {END} block")
    return pattern.sub(lambda _: "\n".join([start, *lines, END]), text)


def with_timing_section(text: str, lines: list[str]) -> str:
    """docs/results.md with the timing block replaced, or appended as a section of its own."""
    if f"<!-- generated:{TIMING} -->" in text:
        return replace_block(text, TIMING, lines, "docs/results.md")
    return text.rstrip("\n") + "\n\n" + "\n".join([RESULTS_SECTION, "", f"<!-- generated:{TIMING} -->",
                                                    *lines, END]) + "\n"


# --- the registry -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Block:
    """One generated block: ``doc`` (relative to the root), ``key``, the :data:`SOURCES` it reads
    and ``render(*results) -> lines``, called with the loaded results files in that order."""

    doc: str
    key: str
    sources: tuple[str, ...]
    render: Callable[..., list[str]]


def _reproduce_summary(results: dict) -> list[str]:
    from baselines.reports.paper_text import summary_table

    return summary_table(results)


def _envs(key: str) -> Callable[[dict, dict], list[str]]:
    def render(envs: dict, scale: dict) -> list[str]:
        return envs_docs.blocks(envs, scale)[key]
    return render


def _baselines(key: str) -> Callable[[dict], list[str]]:
    def render(res: dict) -> list[str]:
        return baselines_docs.blocks(res)[key]
    return render


def _model(key: str) -> Callable[[dict], list[str]]:
    def render(scale: dict) -> list[str]:
        from benchmarks import bench_scale

        return bench_scale.model_blocks(scale)[key]
    return render


def _dmpc(res: dict) -> list[str]:
    from benchmarks import bench_dmpc

    return bench_dmpc.markdown(res)


def _policies(res: dict) -> list[str]:
    from benchmarks import bench_policies

    return bench_policies.markdown(res)


def _scale_controllers(res: dict) -> list[str]:
    from benchmarks import make_scale_figures

    return make_scale_figures.markdown_table(res)


def _scale_headline(res: dict) -> list[str]:
    from benchmarks import make_scale_figures

    return make_scale_figures.headline(res)


def _soak(res: dict) -> list[str]:
    from benchmarks import bench_soak

    return bench_soak.doc_lines(res, SOURCES["soak"])


def _rllib(res: dict, training: dict) -> list[str]:
    from benchmarks import bench_rllib

    return bench_rllib.table(res, training).splitlines()


def _first_call(res: dict) -> list[str]:
    from benchmarks import bench_first_call

    return bench_first_call.markdown_table(res)


def _marl(res: dict, training: dict) -> list[str]:
    from benchmarks import marl_docs

    return marl_docs.table(res, training).splitlines()


def _ci_times(res: dict) -> list[str]:
    from benchmarks import ci_times

    return ci_times.block(res)


def _rl_results(res: dict) -> list[str]:
    from benchmarks import agents_results

    return agents_results.markdown(res)


def _grid_agents(res: dict) -> list[str]:
    from benchmarks import grid_agents

    return grid_agents.markdown(res)


def _sb3_training(res: dict) -> list[str]:
    from benchmarks import training_docs

    return training_docs.markdown(res)


def _grid_character(res: dict) -> list[str]:
    from benchmarks import bench_grid_character

    return bench_grid_character.markdown(res)


def _rk4(res: dict) -> list[str]:
    from benchmarks import bench_rk4

    return bench_rk4.markdown(res)


def _imitation(res: dict) -> list[str]:
    from benchmarks import bench_imitation

    return bench_imitation.markdown(res)


def _vf(res: dict) -> list[str]:
    from benchmarks import bench_vf

    return bench_vf.markdown(res)


def _vf_tradeoff(res: dict) -> list[str]:
    from benchmarks import bench_vf

    return bench_vf.tradeoff_markdown(res)


def _defaults(res: dict) -> list[str]:
    from benchmarks import bench_defaults

    return bench_defaults.markdown(res)


def _defaults_readme(res: dict) -> list[str]:
    from benchmarks import bench_defaults

    return bench_defaults.readme_markdown(res)


ENVS_KEYS, BASELINES_KEYS = envs_docs.BLOCKS, baselines_docs.BLOCKS
MODEL_KEYS = ("model-dense-cost", "model-dense-or-sparse")

#: every generated block of README.md and docs/, page by page
BLOCKS: tuple[Block, ...] = (
    Block("README.md", SUMMARY, ("reproduce",), _reproduce_summary),
    Block("README.md", TIMING, ("controllers",), lambda r: timing_markdown(r)),
    Block("README.md", "scale-headline", ("scale_controllers",), _scale_headline),
    Block("README.md", "ci-times", ("ci",), _ci_times),
    Block("README.md", "defaults-learn-summary", ("defaults",), _defaults_readme),
    Block("docs/results.md", TIMING, ("controllers",), lambda r: timing_markdown(r)),
    *(Block("docs/performance.md", k, ("envs", "scale"), _envs(k)) for k in ENVS_KEYS),
    Block("docs/performance.md", "first-call", ("first_call",), _first_call),
    Block("docs/performance.md", "dmpc-cycle", ("dmpc",), _dmpc),
    Block("docs/performance.md", "scale-controllers", ("scale_controllers",), _scale_controllers),
    Block("docs/performance.md", "soak", ("soak",), _soak),
    *(Block("docs/baselines.md", k, ("baselines",), _baselines(k)) for k in BASELINES_KEYS),
    Block("docs/baselines.md", "dmpc-cycle", ("dmpc",), _dmpc),
    Block("docs/agents.md", "sb3-inference", ("policies",), _policies),
    Block("docs/agents.md", "rl-results", ("agents",), _rl_results),
    Block("docs/agents.md", "sb3-training", ("training",), _sb3_training),
    Block("docs/agents.md", "imitation", ("imitation",), _imitation),
    Block("docs/agents.md", "grid-agents", ("grid_agents",), _grid_agents),
    Block("docs/agents.md", "defaults-learn", ("defaults",), _defaults),
    Block("docs/scale-out.md", "rllib-throughput", ("rllib", "training"), _rllib),
    Block("docs/scale-out.md", "sb3-training", ("training",), _sb3_training),
    Block("docs/marl.md", "marl-throughput", ("marl", "training"), _marl),
    *(Block("docs/model.md", k, ("scale",), _model(k)) for k in MODEL_KEYS),
    Block("docs/model.md", "model-rk4-error", ("rk4",), _rk4),
    Block("docs/model.md", "model-grid-character", ("grid_character",), _grid_character),
    Block("docs/voltage-frequency.md", "vf-results", ("vf",), _vf),
    Block("docs/voltage-frequency.md", "vf-tradeoff", ("vf",), _vf_tradeoff),
)


def render_all(root: Path = ROOT, only: set[str] | None = None) -> dict[Path, tuple[str, str]]:
    """Every page with its blocks rewritten: path -> (text now, text from the results files).

    ``only`` limits the rewrite to those block keys. A missing results file or page is an error
    naming it; so is a page without the block's markers (except docs/results.md's timing block,
    which is appended).
    """
    cache: dict[str, dict] = {}

    def load(name: str) -> dict:
        if name not in cache:
            path = root / SOURCES[name]
            if not path.is_file():
                raise FileNotFoundError(f"{path} does not exist (written by its benchmark; see benchmarks/README.md)")
            cache[name] = json.loads(path.read_text())
        return cache[name]

    pages: dict[Path, tuple[str, str]] = {}
    for block in BLOCKS:
        if only is not None and block.key not in only:
            continue
        path = root / block.doc
        if path not in pages:
            if not path.is_file():
                raise FileNotFoundError(f"{path} does not exist")
            text = path.read_text()
            pages[path] = (text, text)
        old, new = pages[path]
        lines = block.render(*(load(s) for s in block.sources))
        if block.doc == "docs/results.md" and block.key == TIMING:
            new = with_timing_section(new, lines)
        else:
            new = replace_block(new, block.key, lines, block.doc)
        pages[path] = (old, new)
    return pages


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a page is out of date")
    parser.add_argument("--only", default="", help="comma-separated block keys to write (default: all; see --list)")
    parser.add_argument("--list", action="store_true", help="print every block: page, key, results files")
    parser.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.list:
        for b in BLOCKS:
            print(f"{b.doc:22s} {b.key:24s} {', '.join(SOURCES[s] for s in b.sources)}")
        return 0
    keys = {b.key for b in BLOCKS}
    only = {k.strip() for k in args.only.split(",") if k.strip()} or None
    if only and only - keys:
        parser.error(f"--only {args.only!r}: unknown block(s) {', '.join(sorted(only - keys))}; see --list")
    pages = render_all(args.root, only)
    stale = [str(p.relative_to(args.root)) for p, (old, new) in pages.items() if old != new]
    if args.check:
        print("out of date: " + ", ".join(stale) if stale else "up to date")
        return 1 if stale else 0
    for path, (old, new) in pages.items():
        if old != new:
            path.write_text(new)
    print("updated: " + (", ".join(stale) or "nothing (already up to date)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
