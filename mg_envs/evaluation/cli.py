"""``mg-eval``: run any installed policy on any scenario, compare policies, list them, run reports.

Usage::

    mg-eval list
    mg-eval run koopman-dmpc --scenario load_step line_switch --preset paper --seed 0 1 --out results
    mg-eval run ppo-shared-paper --scenario random_test --seed 0 1 2
    mg-eval compare droop consensus koopman-dmpc --scenario load_step --out results
    mg-eval compare droop consensus koopman-dmpc central-mpc --grid small6 --scenario my_small6_step.json
    mg-eval reproduce [paper] --out results [--preset stressed] [--quick] [--no-plots]

POLICY is a name registered under the entry-point group ``mg_envs.policies`` by any installed
package (``mg-eval list`` shows each with a line about it; this project registers the reference
controllers of ``baselines`` and the shipped checkpoints of ``agents``), a checkpoint file or
folder (read by the loaders of group ``mg_envs.checkpoint_loaders``), or ``module:object`` (a
policy, or a class or function called with no arguments that returns one). Every policy runs
only through the Policy protocol and :func:`mg_envs.policy.rollout`; see
:mod:`mg_envs.evaluation.registry` for how a package registers one.

Files of ``run`` (and of ``compare``), in ``DIR/<policy>/<scenario>_<preset>seed_argument<N>.*``:

* ``.csv`` / ``.parquet``: one row per control step k = 1..T: ``t_s`` (end of step k), then
  ``v_``, ``p_``, ``q_``, ``omega_``, ``u_`` per inverter (state at the end of step k; u is the
  input held during it), ``action_``, ``reward_`` (of step k) and ``lv_`` ((L V)_i at the end).
* ``.json``: what ran, the events and every metric (keys and units: ``metrics.METRIC_UNITS``).
* ``.png``: voltages, inputs and reactive powers per inverter; events as dotted lines.
* ``summary.json``: every run of the policy and the mean over runs.

``compare`` adds ``comparison.json``, ``comparison.csv`` (one row per policy and run) and
``comparison_<scenario>_<preset>.png``. JSON files are strict JSON: NaN and infinite values are
written as null. A settling time that never came (a voltage still outside the band at the end) is
infinite, so null; every run's ``never_settled`` is true then (a null settling time with
``never_settled`` false means there was no event to settle after).

A folder written before is replaced, not mixed: before a policy's runs are written, the files its
old ``summary.json`` lists (and that summary) are removed, and ``compare`` removes as well the
files and policy folders its old ``comparison.json`` lists; files mg-eval did not write stay.
A policy's folder is named after the policy (a registered name, a checkpoint file's stem, the
object's ``name``), so two policies could share one: ``run`` and ``compare`` refuse to write
into a folder whose ``summary.json`` was written by another policy (another name, file or
``module:object``), and ``run`` refuses a folder that an earlier ``compare`` into the same DIR
lists; the error names the folder, the policy that wrote it and ``--overwrite``, which replaces
it. Nothing is written before every policy has been built for its first run, so a missing
optional extra or a broken checkpoint stops the command before any folder changes.

Scenarios are keyed by name. Two scenarios of the same name from different files (a copy of
``load_step.json`` beside the shipped one) are both run: the shipped one keeps its name, every
other gets ``-`` and the first 8 hex digits of the SHA-1 of its resolved path (``load_step-1a2b3c4d``)
in tables and file names; the same file given twice is a usage error.

Without matplotlib, ``run`` and ``compare`` write every data file and say in one line on stderr
that figures need ``pip install 'mg-envs[plot]'`` (``--no-plots`` asks for none). ``--format
parquet`` without pyarrow is refused before anything is written.

Exit status: 0 success; 1 a runtime error in the inputs (unreadable checkpoint, output folder not
writable, missing optional dependency, a policy failing during its run); 2 bad arguments
(argparse's convention; unknown names come with "did you mean"). ``MG_EVAL_DEBUG=1`` re-raises
runtime errors with their traceback.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from mg_envs import __version__
from mg_envs.errors import did_you_mean
from mg_envs.evaluation.arguments import (
    PRESET_NAMES, grid_argument, horizon_argument, positive_int, seed_argument, validate_presets, validate_scenarios,
)
from mg_envs.evaluation.metrics import METRIC_UNITS, format_table
from mg_envs.scenarios.task import TASKS
from mg_envs.evaluation.output import (
    EvaluationError, UsageError, ensure_writable_dir, mean_metrics, one_line, parquet_writer, write_json,
)
from mg_envs.evaluation.plots import PLOT_EXTRA_HINT, plot_comparison, require_matplotlib
from mg_envs.evaluation.policies import RL_EXTRA_HINT, PolicySource, RunSpec, resolve_policy, safe_name, unique_labels
from mg_envs.evaluation.registry import (
    ReportRequest, installed_checkpoint_loaders, installed_policies, installed_reports, policy_descriptions,
)
from mg_envs.evaluation.runs import (
    RunResult, build_policy, check_folders_free, clear_previous_comparison, comparison_rows, policy_identity, run_all,
)
from mg_envs.grids.grid_io import shipped_grids
from mg_envs.scenarios.shipped import ALIASES, shipped_scenarios

PROG = "mg-eval"


# ------------------------------------------------------------------------ commands
def _can_plot(no_plots: bool) -> bool:
    """False with ``--no-plots``; without matplotlib also False, with one line saying what figures need."""
    if no_plots:
        return False
    try:
        require_matplotlib()
    except ImportError:
        print(f"{PROG}: note: writing the data without figures; figures need matplotlib: {PLOT_EXTRA_HINT} "
              "(--no-plots asks for none)", file=sys.stderr)
        return False
    return True


def _prepare(args, policies: Sequence[str], log) -> tuple[list[PolicySource], list[RunSpec], Path, dict]:
    """Check every argument, resolve every policy and build each for its first run, check the
    output folder; nothing is written before this returns."""
    grid_obj = grid_argument(args.grid)
    presets = args.preset = validate_presets(args.preset, grid_obj)
    scenarios, labels = validate_scenarios(args.scenario, grid_obj, presets)
    grid = None if grid_obj is None else args.grid
    if args.format == "parquet":
        parquet_writer()  # refused here, before any folder exists
    shared: dict = {}
    sources = [resolve_policy(p, shared, log) for p in policies]
    unique_labels(sources)
    if args.horizon is not None:
        ignored = [s.label for s in sources if not s.uses_horizon]
        if ignored:
            log(f"note: --horizon applies to MPC policies only; ignored for {', '.join(ignored)}")
    runs = [RunSpec(sc, preset, seed, args.physics, args.max_cycles, args.horizon, grid, label, args.task)
            for sc, label in zip(scenarios, labels) for preset in presets for seed in args.seed]
    args.plots = _can_plot(args.no_plots)
    out = ensure_writable_dir(args.out)
    check_folders_free(sources, out, overwrite=args.overwrite, in_comparison=args.command == "run")
    # every policy built for its first run before anything is written: a missing extra, a broken
    # checkpoint or a factory that fails stops the command with every folder as it was
    first = {id(src): build_policy(src, runs[0]) for src in sources} if runs else {}
    return sources, runs, out, first


def _logger(quiet: bool) -> Callable[[str], None]:
    if quiet:
        return lambda msg: None
    return lambda msg: print(msg, file=sys.stderr)


def cmd_run(args) -> int:
    log = _logger(args.quiet)
    sources, runs, out, first = _prepare(args, [args.policy], log)
    results = run_all(sources, runs, out, fmt=args.format, plots=args.plots, progress=not args.quiet, first=first)
    src = sources[0]
    print(f"policy: {src.label} ({args.physics} physics)")
    print(format_table({r.run.key: r.metrics for r in results}))
    log(f"wrote {len(results)} run(s) to {out / safe_name(src.label)}")
    return 0


def cmd_compare(args) -> int:
    log = _logger(args.quiet)
    sources, runs, out, first = _prepare(args, args.policies, log)
    clear_previous_comparison(out)
    results = run_all(sources, runs, out, fmt=args.format, plots=args.plots,
                       progress=not args.quiet, per_run_plots=False, first=first)
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.run.label, r.run.preset), []).append(r)
    tables, figures = {}, {}
    for (scenario, preset), group in groups.items():
        table = {src.label: mean_metrics([r.metrics for r in group if r.source is src]) for src in sources}
        key = f"{scenario}/{preset}"
        tables[key] = table
        seeds = sorted({r.run.seed for r in group})
        print(f"== {key} ({args.physics} physics; mean over seed{'s' if len(seeds) > 1 else ''} "
              f"{', '.join(map(str, seeds))}) ==")
        print(format_table(table))
        print()
        if args.plots:
            first = {r.source.label: r.traj for r in group if r.run.seed == seeds[0]}
            name = f"comparison_{safe_name(scenario)}_{preset}.png"
            plot_comparison(first, out / name, title=f"{key} ({args.physics}, seed {seeds[0]})")
            figures[key] = name
    header, rows = comparison_rows(results)
    with open(out / "comparison.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)
    write_json(out / "comparison.json", {
        "policies": [{"label": s.label, "spec": s.spec, "identity": policy_identity(s.spec)} for s in sources],
        "scenarios": sorted({r.run.label for r in results}), "presets": list(args.preset),
        "seeds": list(args.seed), "physics": args.physics, "tables": tables, "figures": figures,
        "files": {"table": "comparison.csv"}, "runs": [r.record for r in results], "metric_units": METRIC_UNITS,
    })
    log(f"wrote comparison.json, comparison.csv and {len(figures)} figure(s) to {out}")
    return 0


def cmd_list(args) -> int:
    width = max((len(n) for n in installed_policies()), default=0)
    print("policies (mg-eval run NAME):")
    for name, text in policy_descriptions().items():
        print(f"  {name:<{width}}  {text}")
    loaders = installed_checkpoint_loaders()
    print("checkpoint loaders (mg-eval run FILE_OR_FOLDER): " + (", ".join(loaders) or f"none ({RL_EXTRA_HINT})"))
    print("reports (mg-eval reproduce NAME): " + (", ".join(installed_reports()) or "none"))
    return 0


def cmd_reproduce(args) -> int:
    reports = installed_reports()
    if args.report_name not in reports:
        names = list(reports)
        raise UsageError(f"unknown report {args.report_name!r}{did_you_mean(args.report_name, names)}; installed: "
                         f"{', '.join(names) or 'none (the baselines package provides paper)'}")
    validate_presets([args.preset])
    if not args.no_plots:
        try:
            require_matplotlib()
        except ImportError as exc:
            raise EvaluationError(f"reproduce writes figures: {one_line(exc)}") from None
    try:
        report_fn = reports[args.report_name].load()
    except Exception as exc:  # noqa: BLE001 - a third-party plugin may fail in any way
        raise EvaluationError(f"report {args.report_name}: loading {reports[args.report_name].value} failed: "
                              f"{type(exc).__name__}: {one_line(exc)}") from None
    out = ensure_writable_dir(args.out)
    report_path = None
    if args.report is not None:
        report_path = Path(args.report)
        ensure_writable_dir(report_path.parent if str(report_path.parent) else Path("."))
    t0 = time.perf_counter()
    report = report_fn(ReportRequest(out=out, preset=args.preset, physics=args.physics, seed=args.seed,
                                     quick=args.quick, plots=not args.no_plots, report=report_path,
                                     progress=not args.quiet, log=_logger(args.quiet)))
    print(f"report: {report} (reproduce took {time.perf_counter() - t0:.1f} s)")
    return 0


# ------------------------------------------------------------------------ parser
class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help (of ``mg-eval``, ``run`` and ``compare``) ends with the installed policies."""

    lists_policies = False

    def format_help(self) -> str:
        text = super().format_help()
        if not self.lists_policies:
            return text
        lines = [f"  {name}: {desc}" for name, desc in policy_descriptions().items()] or ["  (none installed)"]
        return text + "\ninstalled policies:\n" + "\n".join(lines) + "\n"


def _add_common(p: argparse.ArgumentParser) -> None:
    scen = ", ".join(shipped_scenarios() + list(ALIASES))
    p.add_argument("--scenario", nargs="+", default=["load_step"], metavar="S",
                   help=f"scenario names or JSON files (default: load_step); shipped: {scen}")
    p.add_argument("--grid", default=None, metavar="NAME",
                   help=f"the microgrid: a shipped grid ({', '.join(shipped_grids())}), a synthetic one "
                        "(synthetic_meshed_100) or a grid JSON file (default: the paper's ieee14_paper); "
                        "short scenario names find the grid's own scenarios")
    p.add_argument("--preset", nargs="+", default=None, metavar="P",
                   help=f"parameter presets: {', '.join(PRESET_NAMES)} (default: paper), or on --grid the "
                        "grid's own presets (default: the grid's default preset)")
    p.add_argument("--seed", nargs="+", type=seed_argument, default=[0], metavar="N", help="reset seeds (default: 0)")
    p.add_argument("--physics", choices=("phasor", "paper"), default="phasor",
                   help="phasor: full droop model (default); paper: the paper's voltage-only model")
    p.add_argument("--task", choices=TASKS, default=None,
                   help="the control task: voltage (one input per inverter) or voltage_frequency (a_V and a_omega; "
                        "the V+f metrics are added); default: the scenario's, else voltage")
    p.add_argument("--out", type=Path, default=Path("results"), metavar="DIR",
                   help="output folder, created if missing (default: results)")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv",
                   help="per-step signals file format (parquet needs pyarrow; default: csv)")
    p.add_argument("--horizon", type=horizon_argument, default=None, metavar="H",
                   help="prediction horizon H_p of MPC policies (default: the scenario's controller block, "
                        "else 3)")
    p.add_argument("--max-cycles", type=positive_int, default=None, metavar="K",
                   help="stop each episode after K control steps (default: the scenario's duration)")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG figures")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a folder in DIR that another policy of the same name wrote (or, for run, that "
                        "an earlier compare into DIR lists); without it such a folder is an error")
    p.add_argument("--quiet", action="store_true", help="no progress bars or notes (the table still prints)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG, description="Evaluate voltage-control policies on the mg-envs microgrid and "
                               "regenerate the paper's results.",
        epilog="Run 'mg-eval list' for the installed policies, 'mg-eval COMMAND --help' for the options "
               "of a command.")
    parser.lists_policies = True
    parser.add_argument("--version", action="version", version=f"{PROG} (mg-envs) {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    names = ", ".join(installed_policies()) or "none installed"
    policy_help = (f"an installed policy ({names}; listed below); a checkpoint file or folder (SB3 .zip: {RL_EXTRA_HINT}; RLlib folder: the rllib extra); "
                   "or module:object (a policy, or a class/function returning one)")

    p_run = sub.add_parser("run", help="run one policy on every scenario x preset x seed",
                           description="Run one policy on every scenario x preset x seed; print the metrics "
                                       "table and write signals, metrics and plots to DIR/<policy>/.")
    p_run.lists_policies = True
    p_run.add_argument("policy", metavar="POLICY", help=policy_help)
    _add_common(p_run)
    p_run.set_defaults(handler=cmd_run, subparser=p_run)

    p_cmp = sub.add_parser("compare", help="run several policies on the same scenarios and seeds",
                           description="Run several policies on the same scenarios, presets and seeds; print "
                                       "one table per scenario with the policies side by side; write "
                                       "comparison.json/.csv, overlaid plots and every run's files.")
    p_cmp.lists_policies = True
    p_cmp.add_argument("policies", nargs="+", metavar="POLICY", help=policy_help)
    _add_common(p_cmp)
    p_cmp.set_defaults(handler=cmd_compare, subparser=p_cmp)

    p_list = sub.add_parser("list", help="list the installed policies, checkpoint loaders and reports",
                            description="List every policy installed packages register (entry-point group "
                                        "mg_envs.policies) with a line about it, the checkpoint loaders "
                                        "and the reports.")
    p_list.set_defaults(handler=cmd_list, subparser=p_list)

    p_rep = sub.add_parser("reproduce", help="regenerate the paper's results and report.md",
                           description="Run a report an installed package registers (entry-point group "
                                       "mg_envs.reports; baselines registers 'paper': identify the Koopman "
                                       "models afresh, rerun every experiment of the paper this project can, "
                                       "and write figures, results.json and report.md, each result next to "
                                       "the paper's) into DIR.")
    p_rep.add_argument("report_name", nargs="?", default="paper", metavar="REPORT",
                       help="the report to run (default: paper)")
    p_rep.add_argument("--out", type=Path, default=Path("results"), metavar="DIR",
                       help="output folder (default: results)")
    p_rep.add_argument("--preset", default="paper", metavar="P", help="paper (default) or stressed")
    p_rep.add_argument("--physics", choices=("phasor", "paper"), default="phasor", help="plant model (default: phasor)")
    p_rep.add_argument("--seed", type=seed_argument, default=0, metavar="N", help="seed of data and episodes (default: 0)")
    p_rep.add_argument("--quick", action="store_true",
                       help="same code path on fewer identification windows, shorter episodes and fewer "
                            "horizons (for tests; numbers are not the paper's)")
    p_rep.add_argument("--report", default=None, metavar="FILE",
                       help="where the Markdown report goes (default: DIR/report.md); figure links are "
                            "relative to it, e.g. --out docs/results --report docs/results.md")
    p_rep.add_argument("--no-plots", action="store_true",
                       help="write no figures (needs no matplotlib); the report keeps every table")
    p_rep.add_argument("--quiet", action="store_true", help="no progress bars or notes")
    p_rep.set_defaults(handler=cmd_reproduce, subparser=p_rep)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mg-eval``; returns the exit status (see the module docstring)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad argument (2): argparse has printed the message
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        return int(args.handler(args))
    except UsageError as exc:
        args.subparser.print_usage(sys.stderr)
        print(f"{args.subparser.prog}: error: {one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except EvaluationError as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, OSError) as exc:  # bad input no check above turned into a usage error
        if os.environ.get("MG_EVAL_DEBUG"):
            raise
        print(f"{PROG}: error: {type(exc).__name__}: {one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback (MG_EVAL_DEBUG=1 shows it)
        if os.environ.get("MG_EVAL_DEBUG"):
            raise
        print(f"{PROG}: internal error: {type(exc).__name__}: {one_line(exc)} (MG_EVAL_DEBUG=1 shows the "
              "traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
