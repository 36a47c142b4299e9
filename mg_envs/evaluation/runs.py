"""Running policies for ``mg-eval``: build each policy, run every episode, write its files.

:func:`run_all` runs every policy source on every run (scenario x preset x seed) through
:func:`mg_envs.policy.rollout` and writes, per policy, the signals, metrics and figures of each run
and a ``summary.json``; :func:`check_folders_free` holds the rule that a folder is replaced only
by the policy that wrote it; :func:`comparison_rows` and :func:`clear_previous_comparison` serve
``compare``. The files themselves are described in :mod:`mg_envs.evaluation.cli`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mg_envs import __version__
from mg_envs.evaluation.metrics import METRIC_UNITS
from mg_envs.policy.vf_metrics import VF_METRIC_UNITS
from mg_envs.evaluation.output import (
    EvaluationError, clear_previous_run, json_safe, mean_metrics, one_line, write_json, write_signals,
)
from mg_envs.evaluation.plots import plot_trajectory
from mg_envs.evaluation.policies import PolicySource, RunSpec, safe_name
from mg_envs.evaluation.registry import installed_policies
from mg_envs.policy import rollout


def run_record(traj, metrics: dict, *, label: str, spec: str, run: RunSpec, files: dict) -> dict:
    """The JSON description of one run."""
    return {
        "policy": label, "policy_spec": spec, "grid": run.grid or "ieee14_paper",
        "scenario": traj.scenario, "scenario_key": run.label, "preset": traj.preset,
        "physics": traj.physics, "task": traj.task, "seed": traj.seed, "max_cycles": run.max_cycles,
        "horizon": run.horizon, "n_steps": int(traj.actions.shape[0]),
        "control_period_s": float(traj.t_s[1] - traj.t_s[0]) if len(traj.t_s) > 1 else None,
        "failure": traj.failure, "events": [{"t_s": t, "label": e} for t, e in traj.events],
        "never_settled": any(math.isinf(x) for x in metrics.get("settling_time_s", ())),
        "metrics": metrics, "files": files, "mg_envs_version": __version__,
    }


def build_policy(src: PolicySource, run: RunSpec):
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


def run_all(sources: list[PolicySource], runs: list[RunSpec], out: Path, *, fmt: str, plots: bool,
             progress: bool, per_run_plots: bool = True, first: dict | None = None) -> list[RunResult]:
    """Run every source on every run; ``first`` maps ``id(source)`` to its policy already built
    for ``runs[0]`` (:func:`_prepare` builds them before anything is written)."""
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
                                   grid=run.grid, task=run.task)
                    metrics = traj.metrics()
                    if traj.task == "voltage_frequency":  # the V+f metrics beside (the shared keys agree)
                        metrics = {**traj.vf_metrics(), **metrics}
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
                    files["plot"] = f"{run.stem}.png"
                    plot_trajectory(traj, folder / files["plot"], title=f"{src.label} on {run.key} ({run.physics})")
                record = run_record(traj, metrics, label=src.label, spec=src.spec, run=run, files=files)
                write_json(folder / files["metrics"], {**record, "metric_units": {**VF_METRIC_UNITS, **METRIC_UNITS}})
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


def read_index(path: Path) -> dict:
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
    listed = {entry.get("label") for entry in read_index(out / "comparison.json").get("policies", [])
              if isinstance(entry, dict)} if in_comparison else set()
    for src in sources:
        folder = out / safe_name(src.label)
        old = read_index(folder / "summary.json")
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


def comparison_rows(results: list[RunResult]) -> tuple[list[str], list[list]]:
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


def clear_previous_comparison(out: Path) -> None:
    """Remove what an earlier ``compare`` into ``out`` wrote (its comparison.json lists it)."""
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
