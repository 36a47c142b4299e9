"""Packaging and CLI details users hit on a fresh install: licence metadata, --version, strict JSON
for settling times that never come, ``mg-eval reproduce --no-plots`` without matplotlib or torch
(and its numbers against the committed quick run), pinned constraints, generated CI times."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import mg_envs
from mg_envs.evaluation.cli import main
from mg_envs.evaluation.output import json_safe

REPO = Path(__file__).resolve().parents[1]
tomllib = pytest.importorskip("tomllib")  # Python >= 3.11


def strict_json(path: Path):
    def reject(token):
        raise ValueError(f"{path} holds the non-standard JSON constant {token}")

    return json.loads(path.read_text(), parse_constant=reject)


def run_python(code: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=str(REPO),
                          timeout=timeout)


def test_license_file_matches_the_spdx_expression():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    project = meta["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text()
    assert text.splitlines()[0] == "MIT License"
    assert "Permission is hereby granted, free of charge" in text
    # setuptools reads a string licence and license-files from 77 on (PEP 639)
    (req,) = [r for r in meta["build-system"]["requires"] if r.startswith("setuptools")]
    assert int(re.fullmatch(r"setuptools>=(\d+)", req).group(1)) >= 77


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"mg-eval (mg-envs) {mg_envs.__version__}"


def test_json_safe_writes_nan_and_infinities_as_null():
    data = {"a": float("nan"), "b": [float("inf"), -float("inf"), 1.5]}
    assert json_safe(data) == {"a": None, "b": [None, None, 1.5]}


def test_a_settling_time_that_never_comes_is_null_and_flagged(tmp_path):
    # droop alone keeps a steady offset of a few % on the stressed preset: it never settles into
    # the +-0.5 % band after the load step
    args = ["run", "droop", "--preset", "stressed", "--scenario", "load_step", "--max-cycles", "70",
            "--no-plots", "--quiet", "--out", str(tmp_path)]
    assert main(args) == 0
    record = strict_json(tmp_path / "droop" / "load_step_stressed_seed0.json")
    assert record["metrics"]["settling_time_s"] == [None] and record["metrics"]["settling_time_max_s"] is None
    assert record["never_settled"] is True
    # the paper preset's droop stays inside the band: a number, not flagged
    assert main([*args[:3], "paper", *args[4:]]) == 0
    record = strict_json(tmp_path / "droop" / "load_step_paper_seed0.json")
    assert record["metrics"]["settling_time_s"] == [0.0] and record["never_settled"] is False


def test_reproduce_no_plots_without_matplotlib_or_torch_gives_the_committed_quick_numbers(tmp_path):
    """The quick reproduction with neither matplotlib nor torch (nor stable-baselines3) installed:
    the PPO columns run from the shipped actor files, and every number equals the committed
    tests/data/reproduce_quick_results.json (``python -m baselines.reports.check --write-quick``
    writes it) within baselines.reports.check's tolerances: timings aside, floats to a relative
    1e-5, everything else exactly. The full main job takes minutes; it checks itself against
    docs/results/results.json with the same comparison (bash .ci/reproduce)."""
    out = tmp_path / "rep"
    code = ("import sys\n"
            "for name in ('matplotlib', 'torch', 'stable_baselines3'): sys.modules[name] = None\n"
            "from mg_envs.evaluation.cli import main\n"
            f"raise SystemExit(main(['reproduce', '--quick', '--no-plots', '--quiet', '--out', {str(out)!r}]))\n")
    done = run_python(code, timeout=1800)
    assert done.returncode == 0, done.stderr
    assert not (out / "figures").exists() and any((out / "runs").glob("*.csv"))
    from baselines.reports.check import QUICK_FILE, compare_results

    fresh = strict_json(out / "results.json")
    assert fresh["k_faults"]["numbers"]["skipped"] == {}  # every PPO column ran without torch
    assert "ppo-shared-faults" in fresh["k_faults"]["numbers"]["stressed"]["faults/trip"]
    assert compare_results(fresh, strict_json(QUICK_FILE)) == []
    report = (out / "report.md").read_text()
    assert "![" not in report and "## (e) Load step" in report
    results = strict_json(out / "results.json")
    from baselines.reports.paper_text import summary_table

    for key in ("e_load_step", "f_line_switch", "g_comm_change"):
        droop = results[key]["extra"]["droop"]
        # droop keeps its offset (about 0.3 % here), outside the tight 0.05 % band for good
        assert droop["settling_tight_s"] is None and droop["never_settled_tight"] is True
        results[key]["extra"]["koopman-dmpc"] = droop
    assert sum("settling to ±0.05 % never" in line for line in summary_table(results)) == 3


def test_reproduce_without_matplotlib_names_no_plots(tmp_path):
    code = ("import sys; sys.modules['matplotlib'] = None\n"
            "from mg_envs.evaluation.cli import main\n"
            f"raise SystemExit(main(['reproduce', '--quick', '--quiet', '--out', {str(tmp_path)!r}]))\n")
    done = run_python(code)
    assert done.returncode == 1
    assert "reproduce writes figures" in done.stderr and "--no-plots" in done.stderr


# ------------------------------------------------------------------ what the reproduction check compares
def test_the_results_comparison_skips_timings_and_holds_numbers_to_1e_5():
    from baselines.reports.check import compare_results

    committed = {"h": {"stats": {"nmpc": {"solver": "CasADi sqpmethod", "cycle_median_s": 1.4e-4,
                                          "episode_cost": 353.0, "metrics": {"cycle_time_per_inverter_us_p99": 3.0,
                                                                             "settling_time_s": [0.3]}}},
                       "ratios": {"nmpc/koopman-dmpc": {"cycle_median_s": 4.1}}},
                 "timings_s": {"total_s": 57.0}, "runs": {"signals": "docs/results/runs/a.csv"}, "n": 3,
                 "e": {"signals": {"droop": "results/runs/e_droop.csv"}}}
    same = json.loads(json.dumps(committed))
    same["h"]["stats"]["nmpc"]["cycle_median_s"] = 1.4e-2  # a timing: not compared
    same["h"]["stats"]["nmpc"]["metrics"]["cycle_time_per_inverter_us_p99"] = 300.0
    same["h"]["ratios"]["nmpc/koopman-dmpc"]["cycle_median_s"] = 278.0
    same["timings_s"]["total_s"] = 1140.0
    same["runs"]["signals"] = "results/runs/a.csv"  # the same file under another --out
    same["e"]["signals"]["droop"] = "runs/e_droop.csv"
    same["h"]["stats"]["nmpc"]["episode_cost"] = 353.0 * (1 + 5e-6)  # rounding (PPO's float32 on another CPU)
    assert compare_results(same, committed) == []
    other = json.loads(json.dumps(same))
    other["h"]["stats"]["nmpc"]["solver"] = "SciPy SLSQP"
    other["h"]["stats"]["nmpc"]["episode_cost"] = 353.01
    other["h"]["stats"]["nmpc"]["metrics"]["settling_time_s"] = [0.4]  # a time of the physics: compared
    other["n"] = 4
    other["e"]["signals"]["droop"] = "runs/e_other.csv"
    del other["runs"]
    diffs = compare_results(other, committed)
    assert diffs == ["e.signals.droop: file 'e_other.csv' vs 'e_droop.csv'",
                     "h.stats.nmpc.episode_cost: 353.01 vs 353.0 (relative difference 2.83e-05)",
                     "h.stats.nmpc.metrics.settling_time_s[0]: 0.4 vs 0.3 (relative difference 0.25)",
                     "h.stats.nmpc.solver: 'SciPy SLSQP' vs 'CasADi sqpmethod'", "n: 4 vs 3",
                     "runs: missing in the new results"]


# ------------------------------------------------------------------ installs pinned by constraints files
def _pins(path: Path) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version, f"{path}: {line!r} is not pinned with =="
            pins[re.sub(r"[-_.]+", "-", name).lower()] = version
    return pins


@pytest.mark.parametrize("constraints, extras", [("test.txt", ("all", "plot", "nmpc")),
                                                 ("rllib.txt", ("test", "rllib")),
                                                 ("benchmarl.txt", ("test", "benchmarl", "tianshou"))])
def test_every_dependency_is_pinned_by_the_constraints_files_within_pyproject(constraints, extras):
    from packaging.requirements import Requirement
    from packaging.version import Version

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    pins = _pins(REPO / "constraints" / constraints)
    reqs = [Requirement(r) for r in project["dependencies"]]
    reqs += [Requirement(r) for extra in extras for r in project["optional-dependencies"][extra]]
    for req in reqs:
        name = re.sub(r"[-_.]+", "-", req.name).lower()
        assert name in pins, f"constraints/{constraints} pins no {req.name}; run bash .ci/refresh-constraints"
        assert req.specifier.contains(Version(pins[name]), prereleases=True), (
            f"constraints/{constraints} pins {req.name}=={pins[name]}, outside pyproject's {req}; run "
            "bash .ci/refresh-constraints")
    assert Version(pins["torch"]).base_version == "2.13.0" and "pip" in pins
    if constraints == "rllib.txt":  # the lowest Gymnasium and PettingZoo: .ci/test runs the env tests on them
        assert pins["gymnasium"] == "1.2.2"
        (floor,) = [r for r in reqs if r.name == "pettingzoo"]
        assert str(floor.specifier) == f">={pins['pettingzoo']}", (floor, pins["pettingzoo"])


def test_the_ci_scripts_install_from_the_constraints_files():
    calls = {}
    for script in ("setup", "test"):
        text = (REPO / ".ci" / script).read_text()
        assert "pip install" not in text, f".ci/{script} calls pip directly; use install (.ci/lib.sh) with constraints"
        calls[script] = re.findall(r'\binstall "\$\w+" (\S+)', text)
    assert calls == {"setup": ["constraints/test.txt", "constraints/test.txt"],
                     "test": ["constraints/rllib.txt", "constraints/benchmarl.txt"]}
    lib = (REPO / ".ci" / "lib.sh").read_text()
    assert lib.count('--constraint "$constraints"') == 2


def test_the_readme_carries_the_ci_times_of_the_results_file():
    """README.md's ci-times block is what benchmarks/ci_times.py writes from benchmarks/results_ci.json."""
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "ci_times.py"), "--check"], capture_output=True,
                          text=True, cwd=str(REPO))
    assert done.returncode == 0, done.stderr
    path = REPO / "benchmarks" / "results_ci.json"
    readme = (REPO / "README.md").read_text()
    if not path.is_file():  # not measured yet: the block says so and how
        assert "Not measured yet: `benchmarks/results_ci.json` does not exist." in readme
        return
    results = json.loads(path.read_text())
    parts = [p["part"] for p in results["parts"]]
    assert {"test job: test suite", "main job: mg-eval reproduce", "main job: install (plot, nmpc extras)"} <= set(parts)
    for p in results["parts"]:
        assert p["exit_status"] == 0 and p["wall_s"] > 0 and f"| {p['part']} |" in readme
