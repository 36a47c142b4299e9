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
``make_scale_figures.py``, ``bench_soak.py``, ``bench_rllib.py``, ``bench_marl.py``, ``agents_results.py``,
``bench_scale.py``, ``bench_training.py``, ``bench_imitation.py``, ``bench_defaults.py``); this file holds the controller comparison's writer (:func:`timing_markdown`)
and the registry. Figures (PNG) are drawn by the benchmark scripts, not here.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import baselines_docs, envs_docs  # noqa: E402  (neither imports the package)
from benchmarks.docs_text import box_text as _box  # noqa: E402
from benchmarks.docs_text import held_to_text  # noqa: E402,F401  (re-exported for the generators)
from benchmarks.docs_text import weights_text as _weights  # noqa: E402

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
    "imitation": "benchmarks/results_imitation.json",
    "defaults": "benchmarks/results_defaults.json",
}


def _num(x, fmt: str = ".3g") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if x == "inf" or (isinstance(x, float) and math.isinf(x)):
        return "never"
    return format(float(x), fmt)


def _us(x) -> str:
    """A time in µs: three significant digits, whole microseconds from 100 µs on."""
    return _num(x, ".0f") if x is not None and abs(float(x)) >= 100 else _num(x)


def _pair(stats: dict) -> str:
    return f"{_us(stats['median_us'])} / {_us(stats['p99_us'])}" if stats.get("n") else "-"


def _span(values, fmt: str = ".0f") -> str:
    lo, hi = format(min(values), fmt), format(max(values), fmt)
    return lo if lo == hi else f"{lo}–{hi}"


def why_costs_differ(case: dict) -> str:
    """One generated paragraph: what the common cost charges and who is held to the box."""
    rows = {n: r for n, r in case["controllers"].items() if r["available"]}
    boxed = {n: r for n, r in rows.items() if (r.get("held_to") or {}).get("box_v") is not None}
    free = {n: r for n, r in rows.items() if n not in boxed}
    box, ref, cw = case["box_v"], case["v_ref_v"], case["cost_weights"]
    text = (f"Why the costs differ: every controller is charged one common cost ({_weights(cw)}, around "
            f"V_ref = {ref:.2f} V, no box); only the MPCs are held to the {_box(box)} box")
    if box[0] > ref or box[1] < ref:
        text += (f", which lies {'above' if box[0] > ref else 'below'} V_ref, so staying inside it is charged to "
                 "them as voltage error")
    mpc_w = next(iter(boxed.values()))["held_to"]["weights"] if boxed else None
    if mpc_w and (mpc_w["q"], mpc_w["r"], mpc_w["s"]) != (cw["q"], cw["r"], cw["s"]):
        shares = [100 * r["cost_terms"]["input"] / r["episode_cost"] for r in boxed.values() if r["episode_cost"]]
        text += f"; they minimise their own weights ({_weights(mpc_w)})"
        if shares:
            text += f", and under the common cost's weights their input moves are {_span(shares)} % of their cost"
    times = [r["time_outside_box_s"] for r in rows.values()]
    if all(t == 0 for t in times):
        return text + ". Every controller stays inside the box throughout, so the costs compare like for like on it."
    length = next(iter(rows.values()))["episode_s"]
    return (text + f". Seconds outside the box (any inverter more than {case['box_tol_v']:g} V past it, of "
            f"{_num(length)} s), not held to it: "
            + ", ".join(f"{n} {_num(r['time_outside_box_s'])}" for n, r in free.items())
            + "; held to it: " + ", ".join(f"{n} {_num(r['time_outside_box_s'])}" for n, r in boxed.items()) + ".")


def timing_markdown(bench: dict) -> list[str]:
    """The timing block's lines from a ``bench_controllers.py`` JSON dict."""
    m = bench["machine"]
    lines = [f"Generated from `benchmarks/results_controllers.json` ({bench['generated']}; {m['cpu']}, "
             f"{m['n_cpus']} CPUs, load average {bench['load_average_before'][0]} before and "
             f"{bench['load_average_after'][0]} after; {bench['wall_time_s']} s)."]
    if bench["quick"]:
        lines += ["", "> **Quick run**: a few steps to check that the benchmark runs, not a measurement."]
    crit = bench["competence_criteria"]
    tol = ", ".join(f"±{100 * v:g} % ({k})" for k, v in crit["settle_tol_frac"].items())
    repeats = bench["cases"][0]["repeats"]
    lines += ["", f"Times per control step in µs, median / p99 over every step of {repeats} "
              f"episode{'s' if repeats != 1 else ''}: *solver* as the local controller reports it, *cycle* one inverter's whole controller "
              "(where each inverter's controller runs separately), *fleet* `act()` for all five inverters (every "
              f"controller). *Competent*: {crit['settle_after_s']:g} s after each event every inverter within {tol} "
              f"of V_ref, inside {100 * (1 - crit['band_frac']):g}–{100 * (1 + crit['band_frac']):g} % V_ref "
              f"throughout, finite cost, at most {100 * crit['max_failure_frac']:g} % failed solves."]
    for case in bench["cases"]:
        box = _box(case["box_v"])
        lines += ["", f"**{case['scenario']}** (preset {case['preset']}, T_s = {case['control_period_s']:g} s, "
                  f"{case['steps_per_episode']} steps). *Held to*: what each controller optimises or obeys. "
                  f"*Episode cost*: the common cost ({_weights(case['cost_weights'])}), total = voltage + input + "
                  f"consensus terms. *Outside {box}*: seconds in which any inverter is more than "
                  f"{case['box_tol_v']:g} V outside the MPCs' box (`mg_envs.evaluation.metrics.time_outside_box_s`).", "",
                  "| controller | held to | solver (µs) | cycle per inverter (µs) | fleet act() (µs) "
                  f"| episode cost (V²) | RMS dev (%) | outside {box} (s) | settling (s) | competent |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in case["controllers"].items():
            if not r["available"]:
                lines.append(f"| {name} | {held_to_text(r.get('held_to'))} | not available: {r['unavailable']} "
                             "| | | | | | | |")
                continue
            competent = "yes" if r["competent"] else "no: " + "; ".join(r["reasons"])
            t = r["cost_terms"]
            cost = f"{_num(r['episode_cost'], '.4g')} = " + " + ".join(
                _num(t[k], ".0f" if abs(t[k]) >= 1000 else ".3g") for k in ("voltage", "input", "consensus"))
            lines.append(f"| {name} | {held_to_text(r['held_to'])} | {_pair(r['solver_per_inverter'])} | "
                         f"{_pair(r['cycle_per_inverter'])} | {_pair(r['fleet_act'])} | {cost} | "
                         f"{_num(r['v_rms_dev_pct'])} | {_num(r['time_outside_box_s'])} | "
                         f"{_num(r['settling_time_max_s'])} | {competent.replace('|', '/')} |")
        lines += ["", why_costs_differ(case)]
        sp = case["speedup"]
        paper = (f"paper: {sp['paper_nmpc_cycle_s']:.4f} s / {sp['paper_koopman_cycle_s']:.4f} s = "
                 f"{sp['paper_ratio']:.3g}x (fmincon, per cycle)")
        if sp.get("fastest_competent_nmpc"):
            lines += ["", f"Speed-up: the fastest competent NMPC, `{sp['fastest_competent_nmpc']}`, takes "
                      f"{_num(sp['cycle_per_inverter_ratio'])}x Koopman-DMPC's time per inverter cycle (solver "
                      f"{_num(sp['solver_per_inverter_ratio'])}x, fleet act() {_num(sp['fleet_act_ratio'])}x); "
                      f"{paper}."]
        else:
            lines += ["", f"No competent NMPC on this case, so no speed-up is stated; {paper}."]
    return lines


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
    from baselines.reproduce import summary_table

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
    from benchmarks import bench_marl

    return bench_marl.table(res, training).splitlines()


def _ci_times(res: dict) -> list[str]:
    from benchmarks import ci_times

    return ci_times.block(res)


def _rl_results(res: dict) -> list[str]:
    from benchmarks import agents_results

    return agents_results.markdown(res)


def _sb3_training(res: dict) -> list[str]:
    from benchmarks import bench_training

    return bench_training.markdown(res)


def _imitation(res: dict) -> list[str]:
    from benchmarks import bench_imitation

    return bench_imitation.markdown(res)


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
    Block("docs/agents.md", "defaults-learn", ("defaults",), _defaults),
    Block("docs/scale-out.md", "rllib-throughput", ("rllib", "training"), _rllib),
    Block("docs/scale-out.md", "sb3-training", ("training",), _sb3_training),
    Block("docs/marl.md", "marl-throughput", ("marl", "training"), _marl),
    *(Block("docs/model.md", k, ("scale",), _model(k)) for k in MODEL_KEYS),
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
