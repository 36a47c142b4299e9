"""Write the generated tables of README.md and docs/results.md from the results files.

Two blocks, each between a marker comment and ``<!-- /generated -->``:

* ``<!-- generated:reproduce-summary -->`` (README.md): the summary of the paper reproduction,
  from ``docs/results/results.json`` (``mg-eval reproduce --out docs/results --report
  docs/results.md``) through :func:`baselines.reproduce.summary_table`;
* ``<!-- generated:controller-timing -->`` (README.md and docs/results.md): every controller's
  time per step and closed-loop cost, from ``benchmarks/results_controllers.json``
  (``benchmarks/bench_controllers.py --out ...``);
* the ``<!-- generated:envs-* -->`` blocks of docs/performance.md, from
  ``benchmarks/results_envs.json`` and ``benchmarks/results_scale.json`` through
  ``benchmarks/envs_docs.py`` (also ``bench_envs.py --docs-from``);
* ``<!-- generated:first-call -->`` (docs/performance.md): the first-call table, from
  ``benchmarks/results_first_call.json`` through ``bench_first_call.markdown_table``
  (:func:`first_call_block`).

README.md must carry the markers; docs/results.md is rewritten by ``mg-eval reproduce``, so the
timing block is appended to it when its markers are missing. Run after both producers::

    PYTHONPATH=. python benchmarks/update_docs.py [--check]

``--check`` writes nothing and exits 1 if a file is not what the results files give.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from baselines.reproduce import summary_table  # noqa: E402
from benchmarks import bench_first_call, envs_docs  # noqa: E402

END = "<!-- /generated -->"
TIMING, SUMMARY, FIRST_CALL = "controller-timing", "reproduce-summary", "first-call"
RESULTS_SECTION = "## Every controller in one process: time per step and closed-loop cost"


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
        lines += ["", f"**{case['scenario']}** (preset {case['preset']}, T_s = {case['control_period_s']:g} s, "
                  f"H_p = {case['horizon']}, {case['steps_per_episode']} steps):", "",
                  "| controller | solver (µs) | cycle per inverter (µs) | fleet act() (µs) | episode cost (V²) "
                  "| RMS dev (%) | settling (s) | competent |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, r in case["controllers"].items():
            if not r["available"]:
                lines.append(f"| {name} | not available: {r['unavailable']} | | | | | | |")
                continue
            competent = "yes" if r["competent"] else "no: " + "; ".join(r["reasons"])
            lines.append(f"| {name} | {_pair(r['solver_per_inverter'])} | {_pair(r['cycle_per_inverter'])} | "
                         f"{_pair(r['fleet_act'])} | {_num(r['episode_cost'], '.4g')} | {_num(r['v_rms_dev_pct'])} | "
                         f"{_num(r['settling_time_max_s'])} | {competent.replace('|', '/')} |")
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


def first_call_block(text: str, results: Path, source: str) -> str:
    """docs/performance.md with its first-call block written from ``results``
    (``benchmarks/bench_first_call.py --out benchmarks/results_first_call.json``)."""
    return replace_block(text, FIRST_CALL, bench_first_call.markdown_table(json.loads(results.read_text())), source)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, default=ROOT / "benchmarks" / "results_controllers.json")
    parser.add_argument("--reproduce", type=Path, default=ROOT / "docs" / "results" / "results.json")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    parser.add_argument("--results-md", type=Path, default=ROOT / "docs" / "results.md")
    parser.add_argument("--envs", type=Path, default=ROOT / "benchmarks" / "results_envs.json")
    parser.add_argument("--scale", type=Path, default=ROOT / "benchmarks" / "results_scale.json")
    parser.add_argument("--first-call", type=Path, default=ROOT / "benchmarks" / "results_first_call.json")
    parser.add_argument("--performance-md", type=Path, default=ROOT / "docs" / "performance.md")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file is out of date")
    args = parser.parse_args(argv)
    for path in (args.bench, args.reproduce, args.readme, args.results_md, args.envs, args.scale, args.first_call,
                 args.performance_md):
        if not path.is_file():
            parser.error(f"{path} does not exist")
    timing = timing_markdown(json.loads(args.bench.read_text()))
    summary = summary_table(json.loads(args.reproduce.read_text()))
    readme = args.readme.read_text()
    new_readme = replace_block(replace_block(readme, SUMMARY, summary, str(args.readme)), TIMING, timing,
                               str(args.readme))
    results = args.results_md.read_text()
    new_results = with_timing_section(results, timing)
    perf = args.performance_md.read_text()
    new_perf = envs_docs.render(perf, json.loads(args.envs.read_text()), json.loads(args.scale.read_text()),
                                str(args.performance_md))
    new_perf = first_call_block(new_perf, args.first_call, str(args.performance_md))
    files = ((args.readme, readme, new_readme), (args.results_md, results, new_results),
             (args.performance_md, perf, new_perf))
    stale = [str(p) for p, old, new in files if old != new]
    if args.check:
        print("out of date: " + ", ".join(stale) if stale else "up to date")
        return 1 if stale else 0
    for path, _, new in files:
        path.write_text(new)
    print("updated: " + (", ".join(stale) or "nothing (already up to date)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
