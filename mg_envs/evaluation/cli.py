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

Files of ``run`` (and of ``compare``), in ``DIR/<policy>/<scenario>_<preset>_seed<N>.*``:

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
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mg_envs.errors import PresetError, ScenarioError, did_you_mean
from mg_envs.evaluation.output import (
    EvaluationError, UsageError, clear_previous_run, ensure_writable_dir, json_safe, mean_metrics, one_line,
    parquet_writer, write_json, write_signals,
)
from mg_envs.evaluation.policies import (
    RL_EXTRA_HINT, PolicySource, RunSpec, resolve_policy, safe_name, scenario_labels, unique_labels,
)
from mg_envs.evaluation.plots import PLOT_EXTRA_HINT
from mg_envs.evaluation.registry import ReportRequest, installed_policies, installed_reports, policy_descriptions
from mg_envs.evaluation.metrics import METRIC_UNITS, format_table
from mg_envs.grids.presets import get_preset
from mg_envs.scenarios.shipped import ALIASES, load_scenario, shipped_scenarios
from mg_envs.scenarios.scenario import Scenario

PROG = "mg-eval"
PRESET_NAMES = ("paper", "stressed")


# ------------------------------------------------------------------------ arguments
def _load_grid(name: str | None):
    """The Grid of ``--grid`` (None: the paper grid, left as None), or UsageError."""
    if name is None:
        return None
    from mg_envs.errors import GridError
    from mg_envs.grids.grid_io import load_grid

    try:
        return load_grid(name)
    except GridError as exc:
        raise UsageError(one_line(exc)) from None


def _scenario_source(name: str, grid) -> str:
    """Where scenario argument ``name`` is read from: its resolved file path (or the name itself)."""
    from mg_envs.scenarios.shipped import is_file_argument, scenario_path

    if is_file_argument(name, grid):
        return str(Path(name).resolve())
    try:
        return str(Path(scenario_path(name, grid)).resolve())
    except (ScenarioError, OSError, ValueError):
        return name


def _validate_scenarios(names: Sequence[str], grid=None,
                        presets: Sequence[str] = ()) -> tuple[list[Scenario], list[str]]:
    """Scenarios by name or file (on ``grid`` its own first, each checked against it) and their labels."""
    from mg_envs.scenarios.schedule import compile_scenario

    out = []
    for name in names:
        try:
            sc = load_scenario(name, grid)
            if grid is not None:
                for preset in presets:
                    compile_scenario(sc, grid, get_preset(preset, grid))
        except ScenarioError as exc:
            raise UsageError(one_line(exc) if grid is None else f"--grid {grid.name}: {one_line(exc)}") from None
        out.append(sc)
    return out, scenario_labels(out, [_scenario_source(n, grid) for n in names])


def _validate_presets(names: Sequence[str] | None, grid=None) -> list[str]:
    """Preset names (None: ``paper``, or the default preset of ``grid``), or UsageError."""
    if grid is not None:
        out = []
        for name in names or [None]:
            try:
                out.append(get_preset(name, grid).name)
            except PresetError as exc:
                raise UsageError(one_line(exc)) from None
        return out
    names = ["paper"] if names is None else names
    for name in names:
        if name not in PRESET_NAMES:
            raise UsageError(f"unknown preset {name!r}{did_you_mean(name, PRESET_NAMES)}; expected one of "
                             f"{', '.join(PRESET_NAMES)}")
        try:
            get_preset(name)
        except PresetError as exc:
            raise UsageError(one_line(exc)) from None
    return list(names)


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what} >= {low} but got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected {what} >= {low} but got {value}")
    return value


def _positive_int(text: str) -> int:
    return _int_at_least(text, 1, "an integer")


def _seed(text: str) -> int:
    return _int_at_least(text, 0, "an integer seed")


def _horizon(text: str) -> int:
    from mg_envs.scenarios.reader import MAX_HORIZON

    value = _int_at_least(text, 1, "an integer")
    if value > MAX_HORIZON:
        raise argparse.ArgumentTypeError(f"expected a horizon of at most {MAX_HORIZON} control steps but got {value}")
    return value


def _can_plot(no_plots: bool) -> bool:
    """False with ``--no-plots``; without matplotlib also False, with one line saying what figures need."""
    if no_plots:
        return False
    from mg_envs.evaluation.plots import require_matplotlib

    try:
        require_matplotlib()
    except ImportError:
        print(f"{PROG}: note: writing the data without figures; figures need matplotlib: {PLOT_EXTRA_HINT} "
              "(--no-plots asks for none)", file=sys.stderr)
        return False
    return True


# ------------------------------------------------------------------------ running
def run_record(traj, metrics: dict, *, label: str, spec: str, run: RunSpec, files: dict) -> dict:
    """The JSON description of one run."""
    from mg_envs import __version__

    return {
        "policy": label, "policy_spec": spec, "grid": run.grid or "ieee14_paper",
        "scenario": traj.scenario, "scenario_key": run.label, "preset": traj.preset,
        "physics": traj.physics, "seed": traj.seed, "max_cycles": run.max_cycles,
        "horizon": run.horizon, "n_steps": int(traj.actions.shape[0]),
        "control_period_s": float(traj.t_s[1] - traj.t_s[0]) if len(traj.t_s) > 1 else None,
        "failure": traj.failure, "events": [{"t_s": t, "label": e} for t, e in traj.events],
        "never_settled": any(math.isinf(x) for x in metrics.get("settling_time_s", ())),
        "metrics": metrics, "files": files, "mg_envs_version": __version__,
    }


def _build(src: PolicySource, run: RunSpec):
    """``src.make(run)``, with any failure as one EvaluationError naming the policy."""
    try:
        return src.make(run)
    except EvaluationError:
        raise
    except ImportError as exc:
        raise EvaluationError(f"policy {src.spec}: a package it needs is missing: {one_line(exc)}; nothing was "
                              "run or written") from None
    except Exception as exc:  # noqa: BLE001 - a policy may fail in any way; say which
        if os.environ.get("MG_EVAL_DEBUG"):
            raise
        raise EvaluationError(f"policy {src.spec} cannot be built for {run.key}: {type(exc).__name__}: "
                              f"{one_line(exc)}; nothing was run or written") from None


@dataclass
class RunResult:
    source: PolicySource
    run: RunSpec
    traj: Any
    metrics: dict
    record: dict


def _run_all(sources: list[PolicySource], runs: list[RunSpec], out: Path, *, fmt: str, plots: bool,
             progress: bool, per_run_plots: bool = True, first: dict | None = None) -> list[RunResult]:
    """Run every source on every run; ``first`` maps ``id(source)`` to its policy already built
    for ``runs[0]`` (:func:`_prepare` builds them before anything is written)."""
    from mg_envs.policy import rollout

    first = dict(first or {})
    results = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(sources) * len(runs), desc="runs", unit="run")
    try:
        for src in sources:
            folder = out / safe_name(src.label)
            clear_previous_run(folder)
            folder.mkdir(parents=True, exist_ok=True)
            for k, run in enumerate(runs):
                where = f"{src.label} on {run.key}"
                try:
                    policy = first.pop(id(src)) if k == 0 and id(src) in first else src.make(run)
                    traj = rollout(policy, seed=run.seed, progress=progress, scenario=run.scenario,
                                   preset=run.preset, physics=run.physics, max_cycles=run.max_cycles,
                                   grid=run.grid)
                    metrics = traj.metrics()
                except EvaluationError:
                    raise
                except Exception as exc:  # noqa: BLE001 - a policy may fail in any way; say where
                    if os.environ.get("MG_EVAL_DEBUG"):
                        raise
                    raise EvaluationError(f"{where}: {type(exc).__name__}: {one_line(exc)}") from None
                ext = "parquet" if fmt == "parquet" else "csv"
                files = {"signals": f"{run.stem}.{ext}", "metrics": f"{run.stem}.json"}
                write_signals(traj, folder / files["signals"], fmt)
                if plots and per_run_plots:
                    from mg_envs.evaluation.plots import plot_trajectory

                    files["plot"] = f"{run.stem}.png"
                    plot_trajectory(traj, folder / files["plot"], title=f"{src.label} on {run.key} ({run.physics})")
                record = run_record(traj, metrics, label=src.label, spec=src.spec, run=run, files=files)
                write_json(folder / files["metrics"], {**record, "metric_units": METRIC_UNITS})
                results.append(RunResult(src, run, traj, metrics, record))
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    for src in sources:
        mine = [r for r in results if r.source is src]
        write_json(out / safe_name(src.label) / "summary.json", {
            "policy": src.label, "policy_spec": src.spec, "policy_identity": policy_identity(src.spec),
            "runs": [r.record for r in mine],
            "mean": mean_metrics([r.metrics for r in mine]), "metric_units": METRIC_UNITS,
        })
    return results


def policy_identity(spec: str) -> str:
    """What a POLICY argument is, independent of how it was typed: a registered name, a checkpoint
    file's resolved path, else the spec (``module:object``)."""
    if spec in installed_policies():
        return spec
    try:
        path = Path(spec)
        if path.exists():
            return str(path.resolve())
    except (OSError, ValueError):
        pass
    return spec


def _read_index(path: Path) -> dict:
    import json

    try:
        data = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) and "metric_units" in data else {}  # only indexes mg-eval wrote


def check_folders_free(sources: Sequence[PolicySource], out: Path, *, overwrite: bool, in_comparison: bool) -> None:
    """EvaluationError unless each source's folder in ``out`` is free, or its own from an earlier run.

    A folder is taken when its ``summary.json`` was written by another policy (its
    ``policy_identity``, or for older files its ``policy_spec``), and, with ``in_comparison``
    (``run``), when ``out/comparison.json`` lists it. ``overwrite`` allows both.
    """
    if overwrite:
        return
    listed = {entry.get("label") for entry in _read_index(out / "comparison.json").get("policies", [])
              if isinstance(entry, dict)} if in_comparison else set()
    for src in sources:
        folder = out / safe_name(src.label)
        old = _read_index(folder / "summary.json")
        if old:
            old_spec = str(old.get("policy_spec", "?"))
            theirs = old.get("policy_identity") or policy_identity(old_spec)
            if theirs != policy_identity(src.spec):
                raise EvaluationError(
                    f"{folder} holds the runs of policy {old_spec!r} (its summary.json), not of {src.spec!r}, "
                    f"whose runs are named {src.label!r} too; pass --overwrite to replace them, or choose "
                    "another --out")
        if safe_name(src.label) in listed:
            raise EvaluationError(
                f"{folder} is part of the comparison {out / 'comparison.json'} (policy {src.label!r}); running "
                f"{src.spec!r} alone would replace runs that comparison.csv lists; pass --overwrite to replace "
                "them, or choose another --out")


def _prepare(args, policies: Sequence[str], log) -> tuple[list[PolicySource], list[RunSpec], Path, dict]:
    """Check every argument, resolve every policy and build each for its first run, check the
    output folder; nothing is written before this returns."""
    grid_obj = _load_grid(args.grid)
    presets = args.preset = _validate_presets(args.preset, grid_obj)
    scenarios, labels = _validate_scenarios(args.scenario, grid_obj, presets)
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
    runs = [RunSpec(sc, preset, seed, args.physics, args.max_cycles, args.horizon, grid, label)
            for sc, label in zip(scenarios, labels) for preset in presets for seed in args.seed]
    args.plots = _can_plot(args.no_plots)
    out = ensure_writable_dir(args.out)
    check_folders_free(sources, out, overwrite=args.overwrite, in_comparison=args.command == "run")
    # every policy built for its first run before anything is written: a missing extra, a broken
    # checkpoint or a factory that fails stops the command with every folder as it was
    first = {id(src): _build(src, runs[0]) for src in sources} if runs else {}
    return sources, runs, out, first


def _logger(quiet: bool) -> Callable[[str], None]:
    if quiet:
        return lambda msg: None
    return lambda msg: print(msg, file=sys.stderr)


def cmd_run(args) -> int:
    log = _logger(args.quiet)
    sources, runs, out, first = _prepare(args, [args.policy], log)
    results = _run_all(sources, runs, out, fmt=args.format, plots=args.plots, progress=not args.quiet, first=first)
    src = sources[0]
    print(f"policy: {src.label} ({args.physics} physics)")
    print(format_table({r.run.key: r.metrics for r in results}))
    log(f"wrote {len(results)} run(s) to {out / safe_name(src.label)}")
    return 0


def _comparison_rows(results: list[RunResult]) -> tuple[list[str], list[list]]:
    keys = list(METRIC_UNITS)
    header = ["policy", "scenario", "preset", "physics", "seed", *keys]
    rows = []
    for r in results:
        cells = []
        for k in keys:
            v = json_safe(r.metrics.get(k))
            cells.append(" ".join(str(x) for x in v) if isinstance(v, list) else ("" if v is None else v))
        rows.append([r.source.label, r.run.label, r.run.preset, r.run.physics, r.run.seed, *cells])
    return header, rows


def _clear_previous_comparison(out: Path) -> None:
    """Remove what an earlier ``compare`` into ``out`` wrote (its comparison.json lists it)."""
    import json

    index = out / "comparison.json"
    try:
        old = json.loads(index.read_text()) if index.is_file() else {}
    except (OSError, ValueError):
        old = {}
    policies = old.get("policies") if isinstance(old, dict) else None
    for entry in policies if isinstance(policies, list) else []:
        label = entry.get("label") if isinstance(entry, dict) else None
        if isinstance(label, str) and safe_name(label) == label:
            folder = out / label
            clear_previous_run(folder)
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
    clear_previous_run(out, "comparison.json", ("figures", "files"), runs=False)


def cmd_compare(args) -> int:
    log = _logger(args.quiet)
    sources, runs, out, first = _prepare(args, args.policies, log)
    _clear_previous_comparison(out)
    results = _run_all(sources, runs, out, fmt=args.format, plots=args.plots,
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
            from mg_envs.evaluation.plots import plot_comparison

            first = {r.source.label: r.traj for r in group if r.run.seed == seeds[0]}
            name = f"comparison_{safe_name(scenario)}_{preset}.png"
            plot_comparison(first, out / name, title=f"{key} ({args.physics}, seed {seeds[0]})")
            figures[key] = name
    header, rows = _comparison_rows(results)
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
    from mg_envs.evaluation.registry import installed_checkpoint_loaders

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
    _validate_presets([args.preset])
    if not args.no_plots:
        from mg_envs.evaluation.plots import require_matplotlib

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
    from mg_envs.grids.grid_io import shipped_grids

    p.add_argument("--grid", default=None, metavar="NAME",
                   help=f"the microgrid: a shipped grid ({', '.join(shipped_grids())}), a synthetic one "
                        "(synthetic_meshed_100) or a grid JSON file (default: the paper's ieee14_paper); "
                        "short scenario names find the grid's own scenarios")
    p.add_argument("--preset", nargs="+", default=None, metavar="P",
                   help=f"parameter presets: {', '.join(PRESET_NAMES)} (default: paper), or on --grid the "
                        "grid's own presets (default: the grid's default preset)")
    p.add_argument("--seed", nargs="+", type=_seed, default=[0], metavar="N", help="reset seeds (default: 0)")
    p.add_argument("--physics", choices=("phasor", "paper"), default="phasor",
                   help="phasor: full droop model (default); paper: the paper's voltage-only model")
    p.add_argument("--out", type=Path, default=Path("results"), metavar="DIR",
                   help="output folder, created if missing (default: results)")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv",
                   help="per-step signals file format (parquet needs pyarrow; default: csv)")
    p.add_argument("--horizon", type=_horizon, default=None, metavar="H",
                   help="prediction horizon H_p of MPC policies (default: the scenario's controller block, "
                        "else 3)")
    p.add_argument("--max-cycles", type=_positive_int, default=None, metavar="K",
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
    from mg_envs import __version__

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
    p_rep.add_argument("--seed", type=_seed, default=0, metavar="N", help="seed of data and episodes (default: 0)")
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
