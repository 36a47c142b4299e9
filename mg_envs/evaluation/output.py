"""Files that ``mg-eval`` and the reports write: strict JSON, per-step signals, run records.

Shared by :mod:`mg_envs.evaluation.cli` and the report plugins (``baselines.reports``), so
neither imports the other. Errors meant for the command line are :class:`EvaluationError`
(one line, exit status 1).
"""

from __future__ import annotations

import importlib.util
import json
import math
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Signal file formats; parquet needs pyarrow (or pandas with fastparquet).
FORMATS = ("csv", "parquet")


class EvaluationError(Exception):
    """A runtime error in the user's input: one line on stderr, exit status 1."""

    exit_code = 1


class UsageError(EvaluationError):
    """A bad argument: usage and one line on stderr, exit status 2 (argparse's convention)."""

    exit_code = 2


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return " ".join(str(text).split())


def json_safe(obj):
    """``obj`` as strict JSON values: NaN and +-inf -> None, numpy -> Python, Path -> str."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return None if not math.isfinite(x) else x
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path, data) -> Path:
    """Write ``data`` as strict, indented JSON (see :func:`json_safe`); returns the path."""
    path = Path(path)
    path.write_text(json.dumps(json_safe(data), indent=1, allow_nan=False) + "\n")
    return path


def ensure_writable_dir(path: str | Path) -> Path:
    """Create ``path`` (with parents) and prove it writable with a temporary file; EvaluationError if not."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise EvaluationError(f"output folder {path} exists and is not a folder; choose another with --out") from None
    except OSError as exc:
        raise EvaluationError(f"cannot create output folder {path}: {exc.strerror or exc}; "
                              "choose another with --out") from None
    if not path.is_dir():
        raise EvaluationError(f"output folder {path} is not a folder; choose another with --out")
    try:
        with tempfile.NamedTemporaryFile(dir=path, prefix=".mg-eval-write-test-"):
            pass
    except OSError as exc:
        raise EvaluationError(f"output folder {path} is not writable ({exc.strerror or exc}); "
                              "choose another with --out") from None
    return path


def parquet_writer() -> Callable[[Path, list[str], np.ndarray], None]:
    """A function writing a (T, n) table with named columns as parquet; EvaluationError naming the
    packages when neither pyarrow nor pandas with fastparquet is installed (checked without writing)."""
    if importlib.util.find_spec("pyarrow") is not None:
        def write(path, names, data):
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.table({n: data[:, j] for j, n in enumerate(names)}), str(path))
        return write
    if importlib.util.find_spec("pandas") is not None and importlib.util.find_spec("fastparquet") is not None:
        def write(path, names, data):
            import pandas as pd

            pd.DataFrame(data, columns=names).to_parquet(path, engine="fastparquet")
        return write
    raise EvaluationError("--format parquet needs pyarrow (pip install pyarrow) or pandas with fastparquet; "
                          "or use --format csv")


def trajectory_columns(traj) -> tuple[list[str], np.ndarray]:
    """Column names and the (T, n_columns) table of a Trajectory, one row per control step 1..T.

    Columns: ``t_s`` (end of step k, s), then per inverter ``v_`` (V), ``p_`` (W), ``q_`` (var),
    ``omega_`` (rad/s), ``u_`` (V, held during step k), ``action_``, ``reward_`` and ``lv_`` (V);
    in the voltage-and-frequency task also ``u_omega_`` (rad/s, held during step k).
    """
    n = traj.actions.shape[0]
    blocks = [("v", traj.v[1:n + 1]), ("p", traj.p[1:n + 1]), ("q", traj.q[1:n + 1]),
              ("omega", traj.omega[1:n + 1]), ("u", traj.u[1:n + 1]), ("action", traj.actions),
              ("reward", traj.rewards), ("lv", traj.lv[1:n + 1])]
    if getattr(traj, "u_omega", None) is not None:  # the voltage-and-frequency task's frequency input
        blocks.append(("u_omega", traj.u_omega[1:n + 1]))
    names = ["t_s"] + [f"{key}_{agent}" for key, _ in blocks for agent in traj.agents]
    data = np.column_stack([traj.t_s[1:n + 1]] + [arr for _, arr in blocks]) if n else np.zeros((0, len(names)))
    return names, data


def write_signals(traj, path: Path, fmt: str = "csv") -> Path:
    """Write the per-step signals of ``traj`` as CSV (or parquet); see :func:`trajectory_columns`."""
    if fmt not in FORMATS:
        raise ValueError(f"fmt={fmt!r}; expected one of {', '.join(FORMATS)}")
    names, data = trajectory_columns(traj)
    if fmt == "parquet":
        parquet_writer()(path, names, data)
    else:
        np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.10g")
    return path


def mean_metrics(metrics: Sequence[dict]) -> dict:
    """Mean over runs of metrics dicts: floats averaged, ``failed`` any, lists element-wise."""
    out: dict[str, Any] = {}
    if not metrics:
        return out
    for key in metrics[0]:
        values = [m.get(key) for m in metrics]
        if all(isinstance(v, (bool, np.bool_)) for v in values):
            out[key] = bool(any(values))
        elif all(isinstance(v, (list, tuple)) for v in values):
            lengths = {len(v) for v in values}
            out[key] = np.mean(np.array(values, dtype=float), axis=0).tolist() if len(lengths) == 1 else None
        elif all(isinstance(v, (int, float, np.integer, np.floating)) for v in values):
            x = float(np.mean(np.array(values, dtype=float)))
            out[key] = int(x) if all(isinstance(v, (int, np.integer)) for v in values) and x.is_integer() else x
        else:
            out[key] = None
    return out


def _listed_files(index: Path, keys: Sequence[str], runs: bool) -> list[str]:
    """File names an earlier index file (summary.json, comparison.json) says mg-eval wrote."""
    try:
        data = json.loads(index.read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(data, dict) or "metric_units" not in data:
        return []  # not an index mg-eval wrote
    names = []
    for run in data.get("runs", []) if runs and isinstance(data.get("runs"), list) else []:
        files = run.get("files") if isinstance(run, dict) else None
        if isinstance(files, dict):
            names += [v for v in files.values() if isinstance(v, str)]
    for key in keys:
        value = data.get(key)
        if isinstance(value, dict):
            names += [v for v in value.values() if isinstance(v, str)]
    return names


def clear_previous_run(folder: Path, index: str = "summary.json", keys: Sequence[str] = (),
                       runs: bool = True) -> list[Path]:
    """Delete the files an earlier ``mg-eval`` run wrote into ``folder`` and its ``index`` file.

    Only plain file names listed in ``folder/index`` (with ``runs``, its runs' ``files``; and the
    values of the dicts under ``keys``, e.g. ``figures``) are removed, never a path outside
    ``folder`` nor a file the index does not list, so a folder holds exactly the runs of its
    newest summary and the user's own files stay. An index without ``metric_units`` (not one
    mg-eval wrote) is left alone. Returns the removed paths.
    """
    folder = Path(folder)
    path = folder / index
    if not path.is_file():
        return []
    listed = _listed_files(path, keys, runs)
    if not listed:
        return []
    removed = []
    for name in dict.fromkeys(listed):
        target = folder / name
        if Path(name).name != name or name in ("", ".", "..") or not target.is_file():
            continue
        target.unlink()
        removed.append(target)
    path.unlink()
    removed.append(path)
    return removed
