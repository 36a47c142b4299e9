"""The reports of baselines.reports as mg_envs.reports plugins: run alone, they write their section
between its markers, keep the rest of a report, and refuse settings they do not take."""

from __future__ import annotations

import json

import pytest

import baselines.reports.grids as grids
from baselines.reports.markdown import Section, markers, md_table, section_report, write_section
from mg_envs.evaluation import ReportRequest, UsageError
from mg_envs.evaluation.cli import main


def test_a_markdown_table_writes_nan_inf_and_pipes_readably():
    assert md_table(["a", "b|c"], [[float("nan"), float("inf")], [1.23456, "x|y"]]) == [
        "| a | b\\|c |", "|---|---|", "| - | never |", "| 1.235 | x\\|y |"]


def test_the_grids_report_alone_writes_its_section_numbers_and_keeps_the_rest_of_a_report(tmp_path, monkeypatch):
    monkeypatch.setattr(grids, "shipped_grids", lambda: ["small6"])  # one small grid: seconds, not minutes
    report = tmp_path / "doc.md"
    report.write_text("# Results\n\nkept above\n")
    argv = ["reproduce", "grids", "--quick", "--no-plots", "--quiet", "--out", str(tmp_path / "out"),
            "--report", str(report)]
    assert main(argv) == 0
    numbers = json.loads((tmp_path / "out" / "grids.json").read_text())
    assert list(numbers) == ["small6"] and numbers["small6"]["n_inverters"] == 3
    rows = numbers["small6"]["scenarios"]["load_step"]
    assert sorted(rows) == sorted(grids.CONTROLLERS)
    mark, end = markers(grids.MARKER)
    text = report.read_text()
    assert text.startswith("# Results\n\nkept above\n\n" + mark + "\n## (j) Results on every shipped grid")
    # the summary row of the load step holds the numbers of grids.json, in the controllers' order
    row = next(line for line in text.splitlines() if line.startswith("| small6 | 3 | load_step |"))
    assert row == "| small6 | 3 | load_step | " + " | ".join(
        grids._cell(rows[c]["final_max_dev_pct"]) for c in grids.CONTROLLERS) + " |"
    report.write_text(text + "\nkept below\n")
    assert main(argv) == 0  # a second run replaces its own block only
    again = report.read_text()
    assert again.count(mark) == 1 and again.count(end) == 1
    assert again.startswith("# Results\n\nkept above\n") and again.endswith(f"{end}\n\nkept below\n")
    assert (tmp_path / "out" / "runs" / "grid_small6_load_step_droop.csv").is_file()


@pytest.mark.parametrize(("name", "flag"), [("grids", ["--preset", "stressed"]), ("faults", ["--physics", "paper"])])
def test_a_section_report_refuses_the_settings_it_does_not_take(tmp_path, capsys, name, flag):
    assert main(["reproduce", name, "--quick", "--no-plots", "--quiet", "--out", str(tmp_path), *flag]) == 2
    assert f"the {name} report runs" in capsys.readouterr().err
    assert not (tmp_path / f"{name}.json").exists()


def test_section_report_writes_where_the_request_says(tmp_path):
    calls = []

    def section(figures, runs, report_dir, *, seed, quick, plots, log):
        calls.append((figures, runs, report_dir, seed, quick, plots))
        return Section("x", "(x) T", "P", ["body"], marker="x-results"), {"n": 1}

    request = ReportRequest(out=tmp_path / "o", seed=7, quick=True, plots=False)
    path = section_report(request, "xs", section, what="nothing")
    assert path == tmp_path / "o" / "xs.md"
    assert calls == [(tmp_path / "o" / "figures", tmp_path / "o" / "runs", tmp_path / "o", 7, True, False)]
    assert json.loads((tmp_path / "o" / "xs.json").read_text()) == {"n": 1}
    assert path.read_text() == "<!-- x-results -->\n## (x) T\n\n**Paper:** P\n\nbody\n<!-- /x-results -->\n"
    assert not (tmp_path / "o" / "figures").exists()
    with pytest.raises(UsageError, match=r"the xs report runs nothing; it takes no --preset or --physics "
                                         r"\(got --preset stressed --physics phasor\)"):
        section_report(ReportRequest(out=tmp_path / "p", preset="stressed"), "xs", section, what="nothing")


def test_a_section_without_a_marker_is_not_written_into_a_report(tmp_path):
    with pytest.raises(ValueError, match=r"section 'a' has no marker name; expected one"):
        write_section(tmp_path / "r.md", Section("a", "T", "P"))
