#!/usr/bin/env python
"""Run every benchmark, serially, then every step that writes a generated block of the docs.

Each step is a subprocess of the repository root with ``OPENBLAS_NUM_THREADS=1`` and
``PYTHONPATH`` = the repository root; its stdout and stderr go to a log file per step. The
benchmarks write the committed results files (``benchmarks/results_*.json``; the baselines step
also draws docs/baselines.md's figures); then the figure steps draw the figures that are drawn
from results files (docs/figures/scale_cost.png, docs/figures/soak_memory.png); then
``mg-eval reproduce --out docs/results --report docs/results.md`` rewrites docs/results.md;
then ``benchmarks/update_docs.py`` writes every block between ``<!-- generated:KEY -->`` and
``<!-- /generated -->`` of README.md and docs/ from the results files (``update_docs.py --list``
names them); and last the tests check them (``tests/test_generated_docs.py``,
``tests/test_hand_typed_figures.py`` and the table tests of bench_dmpc.py and bench_policies.py)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/run_all.py              # the full run
    PYTHONPATH=. python benchmarks/run_all.py --quick                             # every quick mode, to a temp folder
    PYTHONPATH=. python benchmarks/run_all.py --only envs,update-docs             # some steps (names: --list)
    PYTHONPATH=. python benchmarks/run_all.py --skip rllib,soak --keep-going

``--quick`` runs each benchmark's quick mode with its results written to a temporary folder
(``--quick-dir``), never to the committed files, and runs no doc step. A progress line per step
goes to stderr with its command and wall time; the summary (which scripts ran, with their
durations: a list of ``{"step", "command", "seconds", "exit_code"}``) is printed to stdout as
JSON and written to ``--summary``. The run stops at the first failing step unless
``--keep-going``; the exit status is 1 if a step failed. ``rllib`` runs with
``.venv-gymnasium-1.2.2/bin/python`` (ray pins gymnasium 1.2.2) and is skipped, with a message,
when that venv does not exist; ``soak`` is skipped when ``benchmarks/bench_soak.py`` does not
exist.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
B = "benchmarks"
RLLIB_PYTHON = ROOT / ".venv-gymnasium-1.2.2" / "bin" / "python"


@dataclass(frozen=True)
class Step:
    """One subprocess: ``args`` after the interpreter; ``quick`` (``{tmp}`` = the quick folder) or None.

    ``python`` is the interpreter (None: this one); ``needs`` a file that must exist, else the
    step is skipped with a message.
    """

    name: str
    args: tuple[str, ...]
    quick: tuple[str, ...] | None
    doc: bool = False
    python: Path | None = None
    needs: Path | None = None


def _r(name: str) -> str:
    return f"{B}/results_{name}.json"


STEPS = (
    # benchmarks: each writes its committed results file
    Step("envs", (f"{B}/bench_envs.py", "--scale-sizes", "", "--out", _r("envs")),
         (f"{B}/bench_envs.py", "--quick", "--scale-sizes", "", "--out", "{tmp}/results_envs.json")),
    Step("scale", (f"{B}/bench_scale.py", "--out", _r("scale")),
         (f"{B}/bench_scale.py", "--quick", "--sizes", "5,100", "--out", "{tmp}/results_scale.json")),
    Step("first-call", (f"{B}/bench_first_call.py", "--out", _r("first_call")),
         (f"{B}/bench_first_call.py", "--quick", "--out", "{tmp}/results_first_call.json")),
    Step("dmpc", (f"{B}/bench_dmpc.py", "--out", _r("dmpc")),
         (f"{B}/bench_dmpc.py", "--horizons", "3", "--repeats", "1", "--out", "{tmp}/results_dmpc.json")),
    Step("batched-dmpc", (f"{B}/bench_batched_dmpc.py", "--out", _r("batched_dmpc")),
         (f"{B}/bench_batched_dmpc.py", "--quick", "--out", "{tmp}/results_batched_dmpc.json")),
    Step("policies", (f"{B}/bench_policies.py", "--out", _r("policies")),
         (f"{B}/bench_policies.py", "--steps", "50", "--presets", "paper", "--out", "{tmp}/results_policies.json")),
    Step("controllers", (f"{B}/bench_controllers.py", "--out", _r("controllers")),
         (f"{B}/bench_controllers.py", "--quick", "--out", "{tmp}/results_controllers.json")),
    Step("scale-controllers", (f"{B}/bench_scale_controllers.py", "--out", _r("scale_controllers")),
         (f"{B}/bench_scale_controllers.py", "--quick", "--out", "{tmp}/results_scale_controllers.json")),
    Step("training", (f"{B}/bench_training.py", "--out", _r("training")),
         (f"{B}/bench_training.py", "--quick", "--out", "{tmp}/results_training.json")),
    # the MARL paths in one run (its BenchMARL part in .venv-benchmarl when that venv exists)
    Step("marl", (f"{B}/bench_marl.py", "--out", _r("marl")),
         (f"{B}/bench_marl.py", "--quick", "--out", "{tmp}/results_marl.json")),
    Step("imitation", (f"{B}/bench_imitation.py", "--no-docs", "--out", _r("imitation")),
         (f"{B}/bench_imitation.py", "--quick", "--figure", "", "--out", "{tmp}/results_imitation.json")),
    Step("grid-character", (f"{B}/bench_grid_character.py", "--out", _r("grid_character")),
         (f"{B}/bench_grid_character.py", "--out", "{tmp}/results_grid_character.json")),
    Step("rk4", (f"{B}/bench_rk4.py", "--out", _r("rk4")),
         (f"{B}/bench_rk4.py", "--quick", "--out", "{tmp}/results_rk4.json")),
    Step("vf", (f"{B}/bench_vf.py", "--out", _r("vf")),
         (f"{B}/bench_vf.py", "--quick", "--no-figures", "--out", "{tmp}/results_vf.json")),
    Step("defaults", (f"{B}/bench_defaults.py", "--jobs", "2", "--out", _r("defaults")),
         (f"{B}/bench_defaults.py", "--quick", "--out", "{tmp}/results_defaults.json")),
    Step("rllib", (f"{B}/bench_rllib.py", "--out", _r("rllib")),
         (f"{B}/bench_rllib.py", "--quick", "--out", "{tmp}/results_rllib.json"), python=RLLIB_PYTHON),
    Step("soak", (f"{B}/bench_soak.py", "--out", _r("soak")),
         (f"{B}/bench_soak.py", "--quick", "--out", "{tmp}/results_soak.json"), needs=ROOT / B / "bench_soak.py"),
    # the results of docs/baselines.md; the full run also draws the page's figures
    Step("baselines", (f"{B}/make_baseline_figures.py", "--out", _r("baselines")),
         (f"{B}/make_baseline_figures.py", "--quick", "--no-figures", "--out", "{tmp}/results_baselines.json")),
    Step("agents", (f"{B}/agents_results.py", "--no-docs", "--out", _r("agents")),
         (f"{B}/agents_results.py", "--seeds", "1", "--no-docs", "--out", "{tmp}/results_agents.json")),
    # evaluates the shipped per-grid checkpoints (retraining them is grid_agents.py --train)
    Step("grid-agents", (f"{B}/grid_agents.py", "--no-docs", "--out", _r("grid_agents")),
         (f"{B}/grid_agents.py", "--seeds", "2", "--grids", "ieee33", "--no-docs", "--out",
          "{tmp}/results_grid_agents.json")),
    # figure steps: draw the figures that are drawn from results files (and their page's block)
    Step("figures-scale", (f"{B}/make_scale_figures.py",), None, doc=True),
    Step("figures-soak", (f"{B}/bench_soak.py", "--docs-from", _r("soak")), None, doc=True,
         needs=ROOT / B / "bench_soak.py"),
    # mg-eval reproduce rewrites docs/results.md; update_docs.py then writes every generated block
    Step("reproduce", ("-m", "mg_envs.evaluation.cli", "reproduce", "--out", "docs/results", "--report",
                       "docs/results.md", "--quiet"), None, doc=True),
    # the quick-mode results the test suite compares a quick reproduction with
    Step("reproduce-quick", ("-m", "baselines.reports.check", "--write-quick"), None, doc=True),
    # both CI jobs in a fresh clone of HEAD, timed part by part (the README's CI table)
    Step("ci", (f"{B}/ci_times.py", "--run", "--out", _r("ci")), None, doc=True),
    Step("update-docs", (f"{B}/update_docs.py",), None, doc=True),
    Step("check-docs", ("-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_generated_docs.py",
                        "tests/test_hand_typed_figures.py",
                        "tests/test_koopman_dmpc.py::test_the_docs_carry_the_timing_table_of_the_results_file",
                        "tests/test_agents.py::test_docs_agents_carries_the_inference_table_of_the_results_file"),
         None, doc=True),
)
NAMES = tuple(s.name for s in STEPS)


def names(text: str, option: str) -> set[str]:
    """The comma-separated step names of ``option``; SystemExit naming an unknown one."""
    got = {x.strip() for x in text.split(",") if x.strip()}
    unknown = sorted(got - set(NAMES))
    if unknown:
        raise SystemExit(f"{option} {text!r}: unknown step(s) {', '.join(unknown)}; expected some of "
                         f"{', '.join(NAMES)}")
    return got


def log(msg: str) -> None:
    print(f"[run_all {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_step(step: Step, quick: bool, tmp: Path, logs: Path) -> dict:
    """Run one step; its summary row (``exit_code`` None when skipped, with the ``skipped`` reason)."""
    python = step.python or Path(sys.executable)
    args = [a.replace("{tmp}", str(tmp)) for a in (step.quick if quick else step.args)]
    row = {"step": step.name, "command": shlex.join([Path(python).name, *args]), "seconds": 0.0, "exit_code": None}
    if step.needs is not None and not step.needs.is_file():
        row["skipped"] = f"{step.needs.relative_to(ROOT)} does not exist"
    elif step.python is not None and not step.python.is_file():
        row["skipped"] = f"{step.python} does not exist (create that venv to run this step)"
    if "skipped" in row:
        log(f"{step.name}: skipped, {row['skipped']}")
        return row
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    out_path = logs / f"{step.name}.log"
    log(f"{step.name}: {python} {shlex.join(args)}  (log: {out_path})")
    t0 = time.perf_counter()
    with out_path.open("w") as out:
        code = subprocess.call([str(python), *args], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    row["seconds"], row["exit_code"] = round(time.perf_counter() - t0, 1), code
    log(f"{step.name}: {'ok' if code == 0 else f'FAILED (exit code {code})'} in {row['seconds']} s")
    if code != 0:
        tail = out_path.read_text(errors="replace").splitlines()[-15:]
        print("\n".join(f"    {line}" for line in tail), file=sys.stderr)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="every benchmark's quick mode, results to --quick-dir, no doc step")
    ap.add_argument("--only", default="", help="comma-separated step names to run (see --list)")
    ap.add_argument("--skip", default="", help="comma-separated step names not to run")
    ap.add_argument("--keep-going", action="store_true", help="run the remaining steps after a failure")
    ap.add_argument("--quick-dir", type=Path, help="where --quick writes its results (default: a new temp folder)")
    ap.add_argument("--log-dir", type=Path, help="one log file per step (default: a new temp folder)")
    ap.add_argument("--summary", type=Path, help="also write the summary JSON to this file")
    ap.add_argument("--list", action="store_true", help="print the steps in order and exit")
    args = ap.parse_args(argv)
    if args.list:
        for s in STEPS:
            print(f"{s.name:24s} {'doc' if s.doc else 'benchmark':9s}  {shlex.join(s.args)}")
        return 0
    only = names(args.only, "--only") if args.only else set(NAMES)
    skip = names(args.skip, "--skip")
    todo = [s for s in STEPS if s.name in only and s.name not in skip and not (args.quick and s.quick is None)]
    if not todo:
        raise SystemExit(f"no step to run (--only {args.only!r}, --skip {args.skip!r}"
                         f"{', --quick runs no doc step' if args.quick else ''})")
    tmp = args.quick_dir or Path(tempfile.mkdtemp(prefix="mg_run_all_quick_"))
    logs = args.log_dir or Path(tempfile.mkdtemp(prefix="mg_run_all_logs_"))
    for folder in (tmp, logs):
        folder.mkdir(parents=True, exist_ok=True)
    log(f"{len(todo)} step(s): {', '.join(s.name for s in todo)}; {'quick, results in ' + str(tmp) if args.quick else 'full run'}; "
        f"load average {os.getloadavg()[0]:.2f}")
    rows, t0 = [], time.perf_counter()
    for step in todo:
        rows.append(run_step(step, args.quick, tmp, logs))
        if rows[-1]["exit_code"] not in (0, None) and not args.keep_going:
            log(f"stopped after {step.name} (--keep-going runs the rest)")
            break
    failed = [r["step"] for r in rows if r["exit_code"] not in (0, None)]
    summary = {"quick": args.quick, "results_dir": str(tmp) if args.quick else str(ROOT / B), "log_dir": str(logs),
               "wall_time_s": round(time.perf_counter() - t0, 1), "failed": failed, "steps": rows}
    text = json.dumps(summary, indent=2)
    print(text)
    if args.summary:
        args.summary.write_text(text + "\n")
    log(f"done in {summary['wall_time_s']} s: {len(rows) - len(failed)} of {len(rows)} step(s) without failure"
        + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
