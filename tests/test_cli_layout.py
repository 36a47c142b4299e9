"""mg-eval's layout: policies by name from any package (entry points), no policy package imported by
mg_envs, and the files of a command keyed and replaced correctly (same-name scenarios, a folder
written before, a missing matplotlib or pyarrow)."""

from __future__ import annotations

import csv
import hashlib
import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mg_envs.evaluation import PolicyRequest
from mg_envs.evaluation.cli import main
from mg_envs.scenarios import scenario_path

REPO = Path(__file__).resolve().parents[1]


def _python(code: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def _copy_of_load_step(folder: Path, t_event_s: float) -> Path:
    data = json.loads(scenario_path("load_step").read_text())
    data["events"][0]["t_s"] = t_event_s
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "load_step.json"
    path.write_text(json.dumps(data))
    return path


# ------------------------------------------------------------------ same-name scenarios
def test_a_copy_of_a_shipped_scenario_is_its_own_row_and_files(tmp_path, capsys):
    copy = _copy_of_load_step(tmp_path / "mine", 2.0)  # same name, its load step at 2 s instead of 5 s
    out = tmp_path / "out"
    assert main(["compare", "droop", "--scenario", "load_step", str(copy), "--max-cycles", "40",
                 "--no-plots", "--quiet", "--out", str(out)]) == 0
    label = "load_step-" + hashlib.sha1(str(copy.resolve()).encode()).hexdigest()[:8]
    printed = capsys.readouterr().out
    assert "== load_step/paper" in printed and f"== {label}/paper" in printed
    with open(out / "comparison.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["scenario"] for r in rows) == sorted(["load_step", label])
    shipped = json.loads((out / "droop" / "load_step_paper_seed0.json").read_text())
    mine = json.loads((out / "droop" / f"{label}_paper_seed0.json").read_text())
    # 40 steps = 4 s: only the copy's step (at 2 s) happened
    assert [e["t_s"] for e in mine["events"] if e["t_s"] > 0] == [2.0]
    assert [e["t_s"] for e in shipped["events"] if e["t_s"] > 0] == []
    assert mine["scenario_key"] == label and shipped["scenario_key"] == "load_step"
    # the copy's extra load pulls the droop-controlled voltages down: not the same run under two names
    def last_voltages(stem):
        path = out / "droop" / f"{stem}_paper_seed0.csv"
        header = path.read_text().splitlines()[0].split(",")
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        return data[-1, [i for i, n in enumerate(header) if n.startswith("v_")]]

    assert np.all(last_voltages(label) < last_voltages("load_step") - 0.01)
    summary = json.loads((out / "droop" / "summary.json").read_text())
    assert len(summary["runs"]) == 2
    tables = json.loads((out / "comparison.json").read_text())["tables"]
    assert set(tables) == {"load_step/paper", f"{label}/paper"}


def test_two_copies_of_the_same_name_both_get_a_hash(tmp_path, capsys):
    a = _copy_of_load_step(tmp_path / "a", 2.0)
    b = _copy_of_load_step(tmp_path / "b", 3.0)
    assert main(["run", "droop", "--scenario", str(a), str(b), "--max-cycles", "5", "--no-plots", "--quiet",
                 "--out", str(tmp_path / "out")]) == 0
    names = sorted(p.name for p in (tmp_path / "out" / "droop").glob("load_step-*_paper_seed0.csv"))
    want = sorted(f"load_step-{hashlib.sha1(str(p.resolve()).encode()).hexdigest()[:8]}_paper_seed0.csv"
                  for p in (a, b))
    assert names == want and names[0] != names[1]


def test_the_same_scenario_twice_is_a_usage_error(tmp_path, capsys):
    shipped = str(scenario_path("load_step"))
    assert main(["run", "droop", "--scenario", "load_step", shipped, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert re.search(r"--scenario names 'load_step' twice \(.*load_step\.json\)", err), err
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ folders written before
def test_compare_into_a_used_folder_leaves_only_the_new_runs(tmp_path, capsys):
    out = tmp_path / "out"
    common = ["--max-cycles", "3", "--no-plots", "--quiet", "--out", str(out)]
    assert main(["compare", "droop", "consensus", "--scenario", "load_step", "line_switch", "--seed", "0", "1",
                 *common]) == 0
    assert len(list((out / "droop").glob("*_seed*.csv"))) == 4
    (out / "notes.txt").write_text("mine")
    (out / "droop" / "notes.txt").write_text("mine too")
    assert main(["compare", "droop", "--scenario", "line_switch", *common]) == 0
    assert not (out / "consensus").exists()  # a policy of the old comparison only
    assert sorted(p.name for p in (out / "droop").iterdir()) == [
        "line_switch_paper_seed0.csv", "line_switch_paper_seed0.json", "notes.txt", "summary.json"]
    assert (out / "notes.txt").read_text() == "mine"
    comparison = json.loads((out / "comparison.json").read_text())
    assert [p["label"] for p in comparison["policies"]] == ["droop"] and len(comparison["runs"]) == 1


def test_run_into_a_used_folder_replaces_the_policy_runs(tmp_path, capsys):
    out = tmp_path / "out"
    common = ["--max-cycles", "3", "--no-plots", "--quiet", "--out", str(out)]
    assert main(["run", "droop", "--scenario", "load_step", "--seed", "0", "1", "2", *common]) == 0
    assert main(["run", "droop", "--scenario", "load_step", "--seed", "5", *common]) == 0
    assert sorted(p.name for p in (out / "droop").iterdir()) == [
        "load_step_paper_seed5.csv", "load_step_paper_seed5.json", "summary.json"]


def test_clearing_removes_only_plain_names_an_mg_eval_index_lists(tmp_path):
    from mg_envs.evaluation.output import clear_previous_run

    folder = tmp_path / "droop"
    folder.mkdir()
    for name in ("a.csv", "b.csv", "mine.txt"):
        (folder / name).write_text("x")
    (tmp_path / "outside.csv").write_text("x")
    runs = [{"files": {"signals": "a.csv", "other": "../outside.csv", "gone": "never_written.csv"}}]
    (folder / "summary.json").write_text(json.dumps({"runs": runs}))  # no metric_units: not mg-eval's
    assert clear_previous_run(folder) == [] and (folder / "a.csv").exists()
    (folder / "summary.json").write_text(json.dumps({"runs": runs, "metric_units": {}}))
    assert clear_previous_run(folder) == [folder / "a.csv", folder / "summary.json"]
    assert sorted(p.name for p in folder.iterdir()) == ["b.csv", "mine.txt"]
    assert (tmp_path / "outside.csv").exists()


# ------------------------------------------------------------------ optional dependencies
def test_run_without_matplotlib_writes_the_data_and_says_so_in_one_line(tmp_path):
    out = tmp_path / "out"
    done = _python(f"""
        import sys; sys.modules['matplotlib'] = None
        from mg_envs.evaluation.cli import main
        raise SystemExit(main(['run', 'droop', '--max-cycles', '4', '--quiet', '--out', {str(out)!r}]))
    """)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in (out / "droop").iterdir()) == [
        "load_step_paper_seed0.csv", "load_step_paper_seed0.json", "summary.json"]
    # (with an empty numba cache the process also says that it compiles the kernels)
    lines = [line for line in done.stderr.strip().splitlines() if not line.startswith("mg_envs: compiling")]
    assert len(lines) == 1 and "figures need matplotlib: pip install 'mg-envs[plot]'" in lines[0], done.stderr
    assert json.loads((out / "droop" / "load_step_paper_seed0.json").read_text())["n_steps"] == 4


def test_parquet_without_pyarrow_creates_no_folder(tmp_path):
    out = tmp_path / "new" / "out"
    done = _python(f"""
        import sys; sys.modules['pyarrow'] = None; sys.modules['fastparquet'] = None
        from mg_envs.evaluation.cli import main
        raise SystemExit(main(['run', 'droop', '--format', 'parquet', '--quiet', '--out', {str(out)!r}]))
    """)
    assert done.returncode == 1
    assert done.stderr.strip() == ("mg-eval: error: --format parquet needs pyarrow (pip install pyarrow) or pandas "
                                   "with fastparquet; or use --format csv")
    assert not (tmp_path / "new").exists()


# ------------------------------------------------------------------ layering
def test_mg_envs_imports_no_policy_package():
    pattern = re.compile(r"^\s*(from|import)\s+(baselines|agents|torch|stable_baselines3)\b", re.M)
    files = list((REPO / "mg_envs").rglob("*.py"))
    assert any(p.parent.name == "evaluation" for p in files)
    assert [p.name for p in files if pattern.search(p.read_text())] == []
    done = _python("""
        import sys
        import mg_envs.evaluation, mg_envs.evaluation.cli, mg_envs.evaluation.plots
        mg_envs.evaluation.cli.build_parser()
        names = mg_envs.evaluation.installed_policies()
        assert 'droop' in names and 'ppo-shared-paper' in names, sorted(names)
        bad = sorted(m for m in sys.modules if m.split('.')[0] in ('baselines', 'agents', 'torch', 'matplotlib'))
        print(bad)
    """)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_reproduce_does_not_import_the_cli():
    done = _python("""
        import sys
        import baselines.reports.paper
        print(sorted(m for m in sys.modules if m.startswith('mg_envs.evaluation.cli')))
    """)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


# ------------------------------------------------------------------ a third-party policy
FAKE_PACKAGE = '''
from mg_envs.evaluation import policy_factory

SEEN = []


class Hold:
    """Holds every secondary input at a fixed fraction of its range."""

    name = "held"

    def __init__(self, level):
        self.level = level

    def reset(self, context):
        self.agents = context.agents

    def act(self, observations):
        import numpy as np

        return {a: np.array([self.level], dtype=np.float32) for a in self.agents}


@policy_factory("holds every input at a quarter of its range (a test plugin)", uses_horizon=True)
def make_hold(request):
    SEEN.append(request)
    return Hold(0.25)


def not_a_factory_result(request):
    return 42


@policy_factory("needs a package that is not installed (a test plugin)")
def needs_extra(request):
    raise ImportError("the frobnicator needs the frob extra: pip install 'fake-mg-plugin[frob]'")
'''


@pytest.fixture
def fake_plugin(tmp_path, monkeypatch):
    """A distribution ``fake-mg-plugin`` on sys.path declaring two mg_envs.policies entry points."""
    site = tmp_path / "site"
    (site / "fake_mg_plugin").mkdir(parents=True)
    (site / "fake_mg_plugin" / "__init__.py").write_text(FAKE_PACKAGE)
    info = site / "fake_mg_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-mg-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[mg_envs.policies]\n"
        "hold-quarter = fake_mg_plugin:make_hold\n"
        "broken-one = fake_mg_plugin:not_a_factory_result\n"
        "needs-extra = fake_mg_plugin:needs_extra\n"
        "missing-one = fake_mg_plugin_gone:make\n")
    monkeypatch.syspath_prepend(str(site))
    yield
    sys.modules.pop("fake_mg_plugin", None)


def test_a_third_party_policy_is_listed_and_runs_by_name(fake_plugin, tmp_path, capsys):
    assert main(["list"]) == 0
    listing = capsys.readouterr().out
    assert re.search(r"^  hold-quarter +holds every input at a quarter of its range \(a test plugin\)$", listing, re.M)
    assert re.search(r"^  missing-one +cannot be loaded from fake_mg_plugin_gone:make: ModuleNotFoundError", listing,
                     re.M)
    assert re.search(r"^  droop +Q-V droop only", listing, re.M)  # the project's own still listed
    assert main(["run", "hold-quarter", "--scenario", "load_step", "--horizon", "7", "--max-cycles", "3",
                 "--no-plots", "--quiet", "--out", str(tmp_path)]) == 0
    import fake_mg_plugin

    (request,) = fake_mg_plugin.SEEN
    assert isinstance(request, PolicyRequest)
    assert (request.name, request.preset, request.physics, request.horizon, request.grid) == (
        "hold-quarter", "paper", "phasor", 7, None)
    assert request.control_period_s == 0.1
    assert not hasattr(request, "scenario") and not hasattr(request, "seed")  # no twin env can be built from it
    with pytest.raises(TypeError):
        request.controller["horizon"] = 1  # read-only
    record = json.loads((tmp_path / "hold-quarter" / "load_step_paper_seed0.json").read_text())
    assert record["policy"] == "hold-quarter" and record["n_steps"] == 3
    # u moves towards +0.25 of its range from the flat start: the held action shows in the signals
    header = (tmp_path / "hold-quarter" / "load_step_paper_seed0.csv").read_text().splitlines()[0].split(",")
    data = np.loadtxt(tmp_path / "hold-quarter" / "load_step_paper_seed0.csv", delimiter=",", skiprows=1, ndmin=2)
    actions = data[:, [i for i, n in enumerate(header) if n.startswith("action_")]]
    np.testing.assert_array_equal(actions, np.full_like(actions, 0.25))


def test_a_plugin_returning_no_policy_is_a_one_line_error(fake_plugin, tmp_path, capsys):
    assert main(["run", "broken-one", "--max-cycles", "2", "--no-plots", "--quiet", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err == ("mg-eval: error: policy broken-one: fake_mg_plugin:not_a_factory_result returned int, which has "
                   "no reset(context) / act(observations)\n")
    assert main(["run", "missing-one", "--quiet", "--out", str(tmp_path)]) == 1
    assert "mg-eval: error: policy missing-one: fake_mg_plugin_gone:make cannot be imported: No module named" in \
        capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["compare", "--help"]])
def test_help_lists_every_installed_policy_with_a_line(fake_plugin, capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out
    for name in ("droop", "koopman-dmpc", "central-mpc", "nmpc-slsqp", "ppo-shared-paper", "ppo-shared-stressed",
                 "hold-quarter"):
        assert re.search(rf"^  {re.escape(name)}: \S", out, re.M), name


def test_unknown_policy_suggests_installed_names(capsys):
    assert main(["run", "ppo-shared-papr", "--quiet"]) == 2
    assert "unknown policy 'ppo-shared-papr' (did you mean 'ppo-shared-paper'?)" in capsys.readouterr().err


def test_unknown_report_is_a_usage_error(tmp_path, capsys):
    assert main(["reproduce", "papr", "--out", str(tmp_path / "r"), "--quiet"]) == 2
    assert "unknown report 'papr' (did you mean 'paper'?); installed: faults, grids, paper" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------ the shipped checkpoints
@pytest.mark.parametrize("name", ["ppo-shared-paper", "ppo-shared-stressed"])
def test_shipped_checkpoints_run_by_name_and_report_their_own_name(name, tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from agents.shipped import SHIPPED, checkpoint_path

    path = checkpoint_path(name)
    import agents

    assert path.parent == Path(agents.__file__).parent / "checkpoints"  # inside the installed package
    preset = SHIPPED[name][1]
    assert main(["run", name, "--preset", preset, "--max-cycles", "3", "--no-plots", "--quiet",
                 "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().out.startswith(f"policy: {name} (")
    summary = json.loads((tmp_path / name / "summary.json").read_text())
    assert summary["policy"] == name and summary["runs"][0]["preset"] == preset
    assert agents.load_policy(path).name == path.stem  # a file is named by its file, never by a registered name


# ------------------------------------------------------------------ names that never collide
def test_every_policy_is_built_before_anything_is_written(fake_plugin, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["compare", "droop", "needs-extra", "--max-cycles", "2", "--no-plots", "--quiet", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err == ("mg-eval: error: policy needs-extra: a package it needs is missing: the frobnicator needs the frob "
                   "extra: pip install 'fake-mg-plugin[frob]'; nothing was run or written\n")
    assert not (out / "droop").exists() and list(out.iterdir()) == []
    # a folder written before stays as it was
    assert main(["compare", "droop", "consensus", "--max-cycles", "2", "--no-plots", "--quiet", "--out", str(out)]) == 0
    before = sorted(p.name for p in (out / "droop").iterdir())
    assert main(["compare", "droop", "needs-extra", "--max-cycles", "3", "--no-plots", "--quiet", "--out", str(out)]) == 1
    assert sorted(p.name for p in (out / "droop").iterdir()) == before and (out / "consensus").is_dir()
    assert json.loads((out / "droop" / "summary.json").read_text())["runs"][0]["n_steps"] == 2


def _checkpoint_copy(folder: Path, stem: str) -> Path:
    """A copy of the shipped ppo_shared_paper checkpoint (zip and actor file) as ``folder/stem.zip``."""
    import agents

    src = Path(agents.__file__).parent / "checkpoints" / "ppo_shared_paper"
    folder.mkdir(parents=True, exist_ok=True)
    for ext in (".zip", ".npz"):
        (folder / f"{stem}{ext}").write_bytes(src.with_suffix(ext).read_bytes())
    return folder / f"{stem}.zip"


def test_a_checkpoint_file_is_named_by_its_file_and_never_replaces_a_shipped_policys_runs(tmp_path, capsys):
    out = tmp_path / "results"
    common = ["--max-cycles", "3", "--no-plots", "--quiet", "--out", str(out)]
    assert main(["compare", "droop", "ppo-shared-paper", *common]) == 0
    shipped_runs = sorted(p.name for p in (out / "ppo-shared-paper").iterdir())
    mine = _checkpoint_copy(tmp_path / "train", "my_ppo")
    capsys.readouterr()
    assert main(["run", str(mine), *common]) == 0
    assert capsys.readouterr().out.startswith("policy: my_ppo (")
    assert json.loads((out / "my_ppo" / "summary.json").read_text())["policy"] == "my_ppo"
    assert sorted(p.name for p in (out / "ppo-shared-paper").iterdir()) == shipped_runs
    with open(out / "comparison.csv") as fh:
        listed = {row["policy"] for row in csv.DictReader(fh)}
    assert listed == {"droop", "ppo-shared-paper"} and all((out / p).is_dir() for p in listed)
    # a file that takes a shipped name is refused: the folder, the policy that wrote it and the flag are named
    impostor = _checkpoint_copy(tmp_path / "elsewhere", "ppo-shared-paper")
    assert main(["run", str(impostor), *common]) == 1
    err = capsys.readouterr().err
    assert f"{out / 'ppo-shared-paper'} holds the runs of policy 'ppo-shared-paper' (its summary.json), not of " \
           f"'{impostor}'" in err and "--overwrite" in err
    assert sorted(p.name for p in (out / "ppo-shared-paper").iterdir()) == shipped_runs
    # the same file however it is typed is the same policy
    assert main(["run", str(mine.parent / ".." / "train" / "my_ppo.zip"), *common]) == 0
    # --overwrite replaces
    assert main(["run", str(impostor), "--overwrite", *common[:-2], "--out", str(tmp_path / "other")]) == 0
    assert main(["compare", str(impostor), "droop", "--overwrite", *common]) == 0
    summary = json.loads((out / "ppo-shared-paper" / "summary.json").read_text())
    assert Path(summary["policy_identity"]) == impostor.resolve()


def test_run_refuses_a_folder_that_a_comparison_lists(tmp_path, capsys):
    out = tmp_path / "o"
    common = ["--max-cycles", "2", "--no-plots", "--quiet", "--out", str(out)]
    assert main(["compare", "droop", "consensus", *common]) == 0
    capsys.readouterr()
    assert main(["run", "droop", "--scenario", "line_switch", *common]) == 1
    err = capsys.readouterr().err
    assert f"{out / 'droop'} is part of the comparison {out / 'comparison.json'} (policy 'droop')" in err
    assert "--overwrite" in err
    assert main(["run", "droop", "--scenario", "line_switch", "--overwrite", *common]) == 0
