"""The evaluation CLI ``mg-eval``: files it writes, their values, and its errors on bad input."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mg_envs.evaluation.cli import main
from mg_envs.evaluation.metrics import METRIC_UNITS

REPO = Path(__file__).resolve().parents[1]
N_INV = 5
SIGNALS = ("v", "p", "q", "omega", "u", "action", "reward", "lv")


def _strict_json(path: Path):
    def reject(token):
        raise ValueError(f"{path} holds the non-standard JSON constant {token}")

    return json.loads(path.read_text(), parse_constant=reject)


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as fh:
        header = next(csv.reader(fh))
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if "error:" in line]


# ---------------------------------------------------------------------------- run
def test_run_droop_writes_signals_metrics_and_plot(tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["run", "droop", "--scenario", "load_step", "--max-cycles", "20", "--out", str(out), "--quiet"]) == 0
    stdout = capsys.readouterr().out
    assert "v_rms_dev_pct" in stdout and "load_step/paper/seed0" in stdout
    folder = out / "droop"
    for ext in ("csv", "json", "png"):
        assert (folder / f"load_step_paper_seed0.{ext}").stat().st_size > 0
    header, data = _read_csv(folder / "load_step_paper_seed0.csv")
    expected = ["t_s"] + [f"{s}_inverter_{i}" for s in SIGNALS for i in range(1, N_INV + 1)]
    assert header == expected
    assert data.shape == (20, len(expected))
    assert np.all(np.isfinite(data))
    np.testing.assert_allclose(data[:, 0], 0.1 * np.arange(1, 21), atol=1e-9)

    # the values are the rollout's, row k = end of step k
    from baselines.droop import droop_policy
    from mg_envs.policy import rollout

    traj = rollout(droop_policy(), seed=0, scenario="load_step", preset="paper", max_cycles=20)
    np.testing.assert_allclose(data[:, 1:1 + N_INV], traj.v[1:], rtol=1e-9)
    assert np.all(data[:, header.index("u_inverter_1")] == 0.0)  # droop: no secondary input

    record = _strict_json(folder / "load_step_paper_seed0.json")
    assert set(METRIC_UNITS) <= set(record["metrics"])
    assert record["n_steps"] == 20 and record["policy"] == "droop" and record["seed"] == 0
    assert record["metrics"]["v_rms_dev_pct"] == pytest.approx(traj.metrics()["v_rms_dev_pct"], rel=1e-9)
    summary = _strict_json(folder / "summary.json")
    assert len(summary["runs"]) == 1 and set(METRIC_UNITS) <= set(summary["mean"])


def test_run_grid_of_scenarios_presets_seeds(tmp_path, capsys):
    out = tmp_path / "grid"
    argv = ["run", "consensus", "--scenario", "load_step", "comm_change", "--preset", "paper", "stressed",
            "--seed", "0", "3", "--max-cycles", "3", "--no-plots", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    files = sorted(p.name for p in (out / "consensus").glob("*.csv"))
    assert len(files) == 8 and "comm_change_stressed_seed3.csv" in files
    assert not list((out / "consensus").glob("*.png"))
    assert "comm_change/stressed/seed3" in capsys.readouterr().out


# ---------------------------------------------------------------------------- compare
def test_compare_lists_every_policy_and_writes_comparison(tmp_path, capsys):
    out = tmp_path / "cmp"
    policies = ["droop", "consensus", "koopman-dmpc"]
    assert main(["compare", *policies, "--scenario", "load_step", "--max-cycles", "20", "--out", str(out),
                 "--quiet"]) == 0
    stdout = capsys.readouterr().out
    header = next(line for line in stdout.splitlines() if line.startswith("metric"))
    assert header.split()[2:] == policies  # policies side by side, as columns
    assert (out / "comparison_load_step_paper.png").stat().st_size > 0
    comparison = _strict_json(out / "comparison.json")
    assert list(comparison["tables"]["load_step/paper"]) == policies
    with open(out / "comparison.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["policy"] for r in rows] == policies
    assert set(METRIC_UNITS) <= set(rows[0])
    # droop never acts; the secondary controllers do
    effort = {r["policy"]: float(r["control_effort_v2s"]) for r in rows}
    assert effort["droop"] == 0.0 and effort["consensus"] > 0 and effort["koopman-dmpc"] > 0


# ---------------------------------------------------------------------------- reproduce
PAPER_ITEMS = ("DataInverterOne", "Koopmaneachinverter", "unitcircle", "errorgenerator1", "loadchange",
               "2linechange", "3graphchange", "algorithmcompa", "differenthorizon")


def test_reproduce_quick_writes_report_and_figures(tmp_path):
    out = tmp_path / "repro"
    assert main(["reproduce", "--quick", "--out", str(out), "--quiet"]) == 0
    report = (out / "report.md").read_text()
    for item in PAPER_ITEMS:
        assert item in report, item
    for key in "abcdefghijk":
        assert f"## ({key})" in report
    assert "0.2098" in report and "0.57" in report  # the paper's times per cycle, beside ours
    figures = re.findall(r"\]\((figures/[^)]+\.png)\)", report)
    from mg_envs.grids.grid_io import shipped_grids

    # (j): one load-step figure per shipped grid; (k): two fault cost charts, link loss and trip
    assert len(figures) == 9 + len(shipped_grids()) + 4
    for rel in figures:
        assert (out / rel).stat().st_size > 0
    results = _strict_json(out / "results.json")
    assert results["settings"]["quick"] is True
    # the Koopman models were fitted in this run; their validation numbers are reported
    fit = results["fits"]["paper basis + constant, T_s = 100 ms"]
    assert len(fit["validation"]["inverters"]) == N_INV


# ---------------------------------------------------------------------------- errors
def test_unknown_policy_is_exit_2_with_did_you_mean(tmp_path, capsys):
    assert main(["run", "dorop", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'droop'" in err
    assert len(_error_lines(err)) == 1


def test_unknown_scenario_via_subprocess(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "mg_envs.evaluation.cli", "run", "droop", "--scenario", "load_stp",
                           "--out", str(tmp_path / "x")], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert "did you mean 'load_step'" in proc.stderr
    assert len(_error_lines(proc.stderr)) == 1
    assert not (tmp_path / "x").exists()  # arguments are checked before anything is written


def test_help_of_every_subcommand(capsys):
    for argv in ([], ["run"], ["compare"], ["reproduce"]):
        assert main([*argv, "--help"]) == 0
    assert "--max-cycles" in capsys.readouterr().out


def test_help_and_the_unknown_scenario_error_list_every_scenario_faults_included(tmp_path, capsys):
    from mg_envs.scenarios import shipped_scenarios

    assert main(["run", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    listed = text.split("shipped: ", 1)[1]
    for name in shipped_scenarios():
        assert name in listed, name
    assert "faults/trip" in listed and "faults/random_test" in listed
    assert main(["run", "droop", "--scenario", "faults/trap", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'faults/trip'" in err and "'faults/no_spanning_tree'" in err and "'load_step'" in err
    assert main(["run", "droop", "--grid", "ieee33", "--scenario", "nmpc_compare", "--out", str(tmp_path)]) == 2
    assert "'faults/link_loss'" in capsys.readouterr().err  # the grid's own list, its faults included


@pytest.mark.parametrize("argv", [["--grid", "small6"], ["--grid", "small6", "--scenario", "faults/link_loss"],
                                  ["--grid", "ieee33", "--scenario", "faults/trip", "faults/packet_drop"]])
def test_every_grid_runs_the_default_and_the_fault_scenarios(argv, tmp_path, capsys):
    """The default scenario (load_step) and the fault scenarios exist on every shipped grid."""
    assert main(["run", "koopman-dmpc", *argv, "--max-cycles", "35", "--no-plots", "--quiet",
                 "--out", str(tmp_path)]) == 0
    grid = argv[1]
    records = sorted((tmp_path / "koopman-dmpc").glob(f"{grid}_*_seed0.json"))
    assert len(records) == max(1, len(argv) - 3)
    for path in records:
        record = json.loads(path.read_text())
        assert record["grid"] == grid and record["failure"] is None and record["n_steps"] == 35
        if record["scenario"] == "faults/trip":  # inverter 2 has tripped at 3 s and its agent left
            assert any("inverters [2] tripped" in e["label"] for e in record["events"])


def test_bad_argument_values_are_exit_2(tmp_path, capsys):
    assert main(["run", "droop", "--max-cycles", "0", "--out", str(tmp_path)]) == 2
    assert main(["run", "droop", "--physics", "phasr", "--out", str(tmp_path)]) == 2
    assert main(["run", "droop", "--preset", "stresed", "--out", str(tmp_path)]) == 2
    assert "did you mean 'stressed'" in capsys.readouterr().err


def test_unreadable_checkpoint_is_exit_1_with_one_line(tmp_path, capsys):
    ckpt = tmp_path / "garbage.zip"
    ckpt.write_bytes(b"\x00this is not a checkpoint\xff" * 10)
    assert main(["run", str(ckpt), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("mg-eval: error:") and "garbage.zip" in err
    assert len(err.splitlines()) == 1


def test_missing_checkpoint_file_is_a_bad_argument(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.zip"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_output_folder_that_is_a_file(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    for out in (blocker, blocker / "sub"):
        assert main(["run", "droop", "--max-cycles", "2", "--out", str(out), "--quiet"]) == 1
        err = capsys.readouterr().err
        assert err.startswith("mg-eval: error:") and str(blocker) in err


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes to read-only folders")
def test_output_folder_not_writable(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert main(["run", "droop", "--max-cycles", "2", "--out", str(locked / "res"), "--quiet"]) == 1
        assert "mg-eval: error:" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


# ---------------------------------------------------------------------------- module:object
POLICY_MODULE = textwrap.dedent('''
    import numpy as np

    class ConstantPolicy:
        """Every inverter asks for a = 0.25 (u = 0.25 u_max)."""
        name = "constant"

        def reset(self, context):
            self.agents = context.agents

        def act(self, observations):
            return {a: np.array([0.25], dtype=np.float32) for a in self.agents}

    def make_constant():
        return ConstantPolicy()

    class NotAPolicy:
        pass
''')


def test_module_object_policy(tmp_path, monkeypatch, capsys):
    (tmp_path / "cli_test_policies.py").write_text(POLICY_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "res"
    assert main(["run", "cli_test_policies:ConstantPolicy", "--max-cycles", "4", "--no-plots", "--quiet",
                 "--out", str(out)]) == 0
    # another object of the same name may not take its folder unless asked
    argv = ["run", "cli_test_policies:make_constant", "--max-cycles", "4", "--no-plots", "--quiet", "--out", str(out)]
    assert main(argv) == 1
    assert "holds the runs of policy 'cli_test_policies:ConstantPolicy'" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0
    header, data = _read_csv(out / "constant" / "load_step_paper_seed0.csv")
    np.testing.assert_allclose(data[:, header.index("action_inverter_3")], 0.25, rtol=1e-6)
    u_max = 0.1 * 120 * np.sqrt(2)  # the paper preset's u_max = 0.1 V_ref
    np.testing.assert_allclose(data[:, header.index("u_inverter_3")], 0.25 * u_max, rtol=1e-5)
    capsys.readouterr()

    assert main(["run", "cli_test_policies:NotAPolicy", "--out", str(out)]) == 2
    assert "not a policy" in capsys.readouterr().err
    assert main(["run", "cli_test_policies:ConstantPolcy", "--out", str(out)]) == 2
    assert "did you mean 'ConstantPolicy'" in capsys.readouterr().err
    assert main(["run", "no_such_module_xyz:Policy", "--out", str(out)]) == 2
    assert "no module named" in capsys.readouterr().err


def test_parquet_without_pyarrow_is_a_clear_error(tmp_path, capsys):
    pytest.importorskip("numpy")
    import importlib.util

    if importlib.util.find_spec("pyarrow") is not None:
        pytest.skip("pyarrow is installed")
    assert main(["run", "droop", "--format", "parquet", "--out", str(tmp_path), "--quiet"]) == 1
    assert "pyarrow" in capsys.readouterr().err


def test_mg_envs_and_baselines_never_import_agents_or_torch():
    """mg_envs (the evaluation layer included) finds policies through entry points and imports no
    policy package; baselines imports no agents, torch or (at module level) matplotlib."""
    up = re.compile(r"^\s*(from|import)\s+(baselines|agents)\b", re.M)
    for path in (REPO / "mg_envs").rglob("*.py"):
        assert not up.search(path.read_text()), path.name
    heavy = re.compile(r"^\s*(from|import)\s+(agents|torch|stable_baselines3)\b|^(from|import)\s+matplotlib\b", re.M)
    for path in (REPO / "baselines").glob("*.py"):
        assert not heavy.search(path.read_text()), path.name


def test_output_folder_that_cannot_be_created_even_by_root(capsys):
    # /proc refuses new folders to everyone, root included (CI runs as root)
    assert main(["run", "droop", "--max-cycles", "2", "--out", "/proc/mg-eval-cannot-exist", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mg-eval: error:" in err[0] and "/proc/mg-eval-cannot-exist" in err[0]


def test_shipped_checkpoint_runs_through_the_entry_point_loader(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    import agents  # the installed package's own copy (a wheel has no repository folder)

    ckpt = Path(agents.__file__).parent / "checkpoints" / "ppo_shared_paper.zip"
    assert main(["run", str(ckpt), "--scenario", "load_step", "--max-cycles", "5", "--out", str(tmp_path),
                 "--no-plots", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("policy: ppo_shared_paper (")
    (path,) = tmp_path.glob("*/load_step_paper_seed0.json")
    assert path.parent.name == "ppo_shared_paper"  # the folder is the checkpoint file's stem
    record = json.loads(path.read_text())
    assert record["metrics"]["n_steps"] == 5
