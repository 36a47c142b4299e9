"""Every generated block of README.md and docs/ is what its results file gives.

``benchmarks/update_docs.py`` writes them (its ``BLOCKS`` registry names every block, its page and
its results files); these tests fail when a block was edited by hand, a results file changed
without regenerating the docs, a page carries a block nobody writes, or a generated table says
something its own numbers contradict. ``tests/test_hand_typed_figures.py`` checks the text
outside the blocks.
"""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def update_docs():
    spec = importlib.util.spec_from_file_location("update_docs", REPO / "benchmarks" / "update_docs.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["update_docs"] = module  # its dataclass looks its module up
    spec.loader.exec_module(module)
    return module


def test_the_docs_are_what_the_results_files_give(update_docs, capsys):
    assert update_docs.main(["--check"]) == 0, capsys.readouterr().out


def test_a_block_is_replaced_and_a_missing_one_named(update_docs):
    text = "a\n<!-- generated:x -->\nold\n<!-- /generated -->\nb\n"
    assert update_docs.replace_block(text, "x", ["new"], "f.md") == "a\n<!-- generated:x -->\nnew\n<!-- /generated -->\nb\n"
    with pytest.raises(ValueError, match=r"f\.md: expected exactly one <!-- generated:y --> \.\.\. <!-- /generated --> block"):
        update_docs.replace_block(text, "y", ["new"], "f.md")
    appended = update_docs.with_timing_section("# report\n", ["row"])
    assert appended.endswith("<!-- generated:controller-timing -->\nrow\n<!-- /generated -->\n")
    assert update_docs.with_timing_section(appended, ["row 2"]).count("generated:controller-timing") == 1


def test_the_speed_up_is_against_the_fastest_competent_nmpc(update_docs):
    bench = json.loads((REPO / "benchmarks" / "results_controllers.json").read_text())
    for case in bench["cases"]:
        rows, sp = case["controllers"], case["speedup"]
        competent = {n: r for n, r in rows.items() if r["kind"] == "nmpc" and r.get("available") and r["competent"]}
        if not competent:
            assert sp["fastest_competent_nmpc"] is None
            continue
        fastest = min(competent, key=lambda n: competent[n]["cycle_per_inverter"]["median_us"])
        assert sp["fastest_competent_nmpc"] == fastest
        dmpc = next(r for r in rows.values() if r["kind"] == "koopman")
        ratio = competent[fastest]["cycle_per_inverter"]["median_us"] / dmpc["cycle_per_inverter"]["median_us"]
        assert sp["cycle_per_inverter_ratio"] == pytest.approx(ratio, abs=0.006)
        text = "\n".join(update_docs.timing_markdown(bench))
        assert f"`{fastest}`" in text and f"{sp['paper_ratio']:.3g}x" in text


@pytest.fixture(scope="module")
def envs_docs():
    spec = importlib.util.spec_from_file_location("envs_docs", REPO / "benchmarks" / "envs_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _results(name: str) -> dict:
    return json.loads((REPO / "benchmarks" / f"results_{name}.json").read_text())


def test_the_performance_page_is_what_the_env_results_give(envs_docs, capsys):
    page = (REPO / "docs" / "performance.md").read_text()
    for key in envs_docs.BLOCKS:
        assert page.count(f"<!-- generated:{key} -->") == 1, key
    assert envs_docs.main(["--check"]) == 0, capsys.readouterr().out


def test_the_summary_states_every_target_with_its_verdict(envs_docs):
    envs, scale = _results("envs"), _results("scale")
    rows = [line for line in envs_docs.summary(envs, scale) if line.startswith("| ") and "agent" in line]
    by = scale["by_size"]
    expected = [envs["met"]["pettingzoo_parallel_step_median_us_max"], envs["met"]["vector_agent_steps_per_s_at_1024_min"]]
    expected += [by[n]["pettingzoo_auto"]["step_median_us"] <= cap
                 for n, cap in scale["targets"]["pettingzoo_step_median_us_max"].items()]
    expected += [by[n]["vector_auto"]["agent_steps_per_s"] >= floor
                 for n, floor in sorted(scale["targets"]["vector_agent_steps_per_s_min"].items(), key=lambda kv: int(kv[0]))]
    assert [row.endswith("| **yes** |") for row in rows] == expected
    assert "100 agents" in rows[2] and "≤ 1,000 µs" in rows[2]
    assert [r.split("vector env, ")[1].split(" ")[0] for r in rows[3:]] == ["5", "100", "1000"]


def test_a_missing_envs_block_is_named(envs_docs):
    with pytest.raises(ValueError, match=r"x\.md: expected exactly one <!-- generated:envs-summary --> \.\.\. <!-- /generated --> block"):
        envs_docs.render("no blocks\n", _results("envs"), _results("scale"), "x.md")


def test_every_block_on_a_page_has_a_writer_and_every_writer_its_block(update_docs):
    written = {(b.doc, b.key) for b in update_docs.BLOCKS}
    pages = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    on_pages = set()
    for page in pages:
        text = re.sub(r"`[^`\n]*`", "", page.read_text())  # markers quoted in the prose are not blocks
        rel = str(page.relative_to(REPO))
        keys = re.findall(r"<!-- generated:([a-z0-9][a-z0-9_-]*) -->", text)
        assert len(keys) == len(set(keys)), f"{rel}: a block appears twice"
        assert text.count("<!-- /generated -->") == len(keys), f"{rel}: unbalanced generated markers"
        on_pages |= {(rel, k) for k in keys}
    assert on_pages - written == set(), "blocks no generator writes (they would be typed by hand)"
    assert written - on_pages == set(), "generators whose block is missing from its page"
    for b in update_docs.BLOCKS:
        assert set(b.sources) <= set(update_docs.SOURCES), b


def test_update_docs_lists_and_rejects_unknown_blocks(update_docs, capsys):
    assert update_docs.main(["--list"]) == 0
    out = capsys.readouterr().out
    assert "README.md" in out and "scale-headline" in out and "benchmarks/results_scale_controllers.json" in out
    with pytest.raises(SystemExit):
        update_docs.main(["--only", "no-such-block"])
    assert "unknown block(s) no-such-block" in capsys.readouterr().err


def test_a_stale_page_is_reported_and_rewritten(update_docs, tmp_path, capsys):
    """--check on a copy of the repository's pages and results with one block edited by hand."""
    import shutil

    for rel in {b.doc for b in update_docs.BLOCKS} | set(update_docs.SOURCES.values()):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / rel, tmp_path / rel)
    readme = tmp_path / "README.md"
    readme.write_text(readme.read_text().replace("<!-- generated:scale-headline -->\n",
                                                 "<!-- generated:scale-headline -->\nhand-typed: 12.7 us\n"))
    assert update_docs.main(["--check", "--root", str(tmp_path)]) == 1
    assert capsys.readouterr().out.strip() == "out of date: README.md"
    assert update_docs.main(["--root", str(tmp_path)]) == 0
    assert "hand-typed" not in readme.read_text()
    assert update_docs.main(["--check", "--root", str(tmp_path)]) == 0


def test_the_controller_table_says_what_each_row_is_held_to_and_counts_the_box(update_docs):
    bench = _results("controllers")
    text = "\n".join(update_docs.timing_markdown(bench))
    for case in bench["cases"]:
        box, ref = case["box_v"], case["v_ref_v"]
        for name, r in case["controllers"].items():
            if not r["available"]:
                continue
            assert f"| {name} | {update_docs.held_to_text(r['held_to'])} |" in text
            # the common cost is the sum of its three terms
            assert sum(r["cost_terms"].values()) == pytest.approx(r["episode_cost"], rel=1e-9)
            assert 0.0 <= r["time_outside_box_s"] <= r["episode_s"] + 1e-9
            # a controller that never comes within its largest deviation of the box is outside it throughout
            lo_pct, hi_pct = 100 * (box[0] / ref - 1), 100 * (box[1] / ref - 1)
            if lo_pct > r["v_max_dev_pct"] + 100 * case["box_tol_v"] / ref or hi_pct < -r["v_max_dev_pct"]:
                assert r["time_outside_box_s"] == pytest.approx(r["episode_s"])
        boxed = [r for r in case["controllers"].values() if (r.get("held_to") or {}).get("box_v") is not None]
        assert boxed and all(r["held_to"]["box_v"] == box for r in boxed)
        assert "Why the costs differ" in text


def test_the_scale_section_leads_with_the_closed_loop_time_and_judges_both():
    sys.path.insert(0, str(REPO))
    from benchmarks import make_scale_figures

    doc = _results("scale_controllers")
    flat = doc["dmpc_flatness"]
    for lines in (make_scale_figures.headline(doc), make_scale_figures.markdown_table(doc)):
        judged = [ln for ln in lines if "flatness target" in ln]
        assert [("in the closed loop of the fleet" in ln, "on its own hardware" in ln) for ln in judged] == \
            [(True, False), (False, True)]
        for ln, key in zip(judged, ("per_inverter_in_fleet_us", "per_inverter_us")):
            f = flat[key]
            ratio = f["median_large_us"] / f["median_small_us"]
            assert f"ratio {ratio:.2f}" in ln
            assert ln.rstrip(".*").endswith("not met") == (ratio > 1 + flat["target_frac"])
    readme = re.search(r"<!-- generated:scale-headline -->.*?<!-- /generated -->", (REPO / "README.md").read_text(),
                       re.S).group(0)
    assert readme.index("in the closed loop of the fleet") < readme.index("on its own hardware")


def test_sb3_throughput_is_one_figure_from_one_file():
    training = _results("training")["shipped_shared"]
    figure = f"{training['trial_median_agent_steps_per_s']:,.0f}"
    assert len(training["trials"]) >= 5 or _results("training")["quick"]
    lo, hi = training["trial_range_agent_steps_per_s"]
    assert lo <= training["trial_median_agent_steps_per_s"] <= hi
    blocks = []
    for page in ("agents.md", "scale-out.md"):
        text = (REPO / "docs" / page).read_text()
        blocks.append(re.search(r"<!-- generated:sb3-training -->.*?<!-- /generated -->", text, re.S).group(0))
        assert f"**{figure} agent-steps/s**" in blocks[-1]
    assert blocks[0] == blocks[1]
    rllib = re.search(r"<!-- generated:rllib-throughput -->.*?<!-- /generated -->",
                      (REPO / "docs" / "scale-out.md").read_text(), re.S).group(0)
    sb3_rows = [ln for ln in rllib.splitlines() if ln.startswith("| SB3")]
    assert len(sb3_rows) == 1 and f"| {figure} (median of" in sb3_rows[0]


def test_the_rllib_results_hold_only_what_its_script_writes():
    import ast

    tree = ast.parse((REPO / "benchmarks" / "bench_rllib.py").read_text())
    main = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main")
    result = next(n.value for n in ast.walk(main) if isinstance(n, ast.Assign)
                  and any(isinstance(t, ast.Name) and t.id == "result" for t in n.targets)
                  and isinstance(n.value, ast.Dict))
    written = {k.value for k in result.keys}
    assert set(_results("rllib")) == written


def test_run_all_runs_each_producer_before_what_reads_its_results(monkeypatch):
    spec = importlib.util.spec_from_file_location("run_all", REPO / "benchmarks" / "run_all.py")
    run_all = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "run_all", run_all)  # its dataclass looks its module up
    spec.loader.exec_module(run_all)
    order = {name: i for i, name in enumerate(run_all.NAMES)}
    producers = [s.name for s in run_all.STEPS if not s.doc]
    for before, after in [*((p, "update-docs") for p in producers), ("scale-controllers", "figures-scale"),
                          ("soak", "figures-soak"), ("reproduce", "update-docs"), ("update-docs", "check-docs")]:
        assert order[before] < order[after], (before, after)
    # every results file a block is written from is written by a step of run_all
    spec_u = importlib.util.spec_from_file_location("update_docs_for_run_all", REPO / "benchmarks" / "update_docs.py")
    update_docs = importlib.util.module_from_spec(spec_u)
    monkeypatch.setitem(sys.modules, "update_docs_for_run_all", update_docs)
    spec_u.loader.exec_module(update_docs)
    written = {a for s in run_all.STEPS for a in s.args if a.endswith(".json")} | {"docs/results/results.json"}
    assert {"docs/results"} <= {a for s in run_all.STEPS for a in s.args}
    assert set(update_docs.SOURCES.values()) <= written
    benchmarks = [s for s in run_all.STEPS if not s.doc]
    assert all(s.quick is not None and "{tmp}" in " ".join(s.quick) for s in benchmarks)  # never the committed files
    assert max(order[s.name] for s in benchmarks) < min(order[s.name] for s in run_all.STEPS if s.doc)
    with pytest.raises(SystemExit, match=r"--skip 'envs,bogus': unknown step\(s\) bogus; expected some of envs, scale"):
        run_all.names("envs,bogus", "--skip")
