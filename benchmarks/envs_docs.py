"""The generated blocks of docs/performance.md that report the environments' benchmarks.

Every figure of the page's sections from "Summary" to "RK4 accuracy" (but the first-call table,
``benchmarks/bench_first_call.py``'s) is written here from
``benchmarks/results_envs.json`` (``bench_envs.py``) and ``benchmarks/results_scale.json``
(``bench_scale.py``), into blocks between ``<!-- generated:KEY -->`` and ``<!-- /generated -->``
(keys in :data:`BLOCKS`). Run after both benchmarks::

    PYTHONPATH=. python benchmarks/bench_envs.py --docs-from benchmarks/results_envs.json [--check]
    PYTHONPATH=. python benchmarks/envs_docs.py [--envs FILE] [--scale FILE] [--doc FILE] [--check]

``--check`` writes nothing and exits 1 when the page is not what the results files give.
The scale table is ``bench_scale.markdown_table``'s, imported (with the package) only to write it.
"""

from __future__ import annotations

import argparse
import re
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
END = "<!-- /generated -->"
#: the block keys, in page order
BLOCKS = ("envs-summary", "envs-machine", "envs-single", "envs-vector", "envs-kernel", "envs-breakdown",
          "envs-memory", "envs-import", "envs-scale", "envs-rk4")
KERNEL_NAMES = {"rows": "row", "blocks": "serial block", "blocks_parallel": "parallel block"}


def _g(x, digits: int = 3) -> str:
    """``x`` with ``digits`` significant digits, thousands separated from 10,000 on."""
    x = float(x)
    if abs(x) >= 10_000:
        return f"{x:,.0f}"
    return f"{x:.{digits}g}" if abs(x) < 10 ** digits else f"{x:,.0f}"


def _pct(share: float) -> str:
    return f"{100 * share:.2g} %" if share < 0.1 else f"{100 * share:.0f} %"


def _m(x: float) -> str:
    return f"{x / 1e6:.3g} M"


def _yes(ok: bool) -> str:
    return "**yes**" if ok else "**no**"


def _load(pair) -> str:
    return " / ".join(f"{x:g}" for x in pair)


def summary(envs: dict, scale: dict | None) -> list[str]:
    """The targets table: the env's (N = 1024, 5-agent step) and the size sweep's."""
    t, meas, met = envs["targets"], envs["measured"], envs["met"]
    pz = envs["pettingzoo_parallel"]["step"]
    v = envs["vector"]["mg_envs"]["1024"]
    lines = ["| target | measured | met |", "|---|---|---|",
             f"| PettingZoo parallel step, 5 agents (`load_step`), median ≤ {_g(t['pettingzoo_parallel_step_median_us_max'])} µs "
             f"| **{_g(meas['pettingzoo_parallel_step_median_us'])} µs** (trial medians {_g(min(pz['trial_medians_us']))}–"
             f"{_g(max(pz['trial_medians_us']))} µs) | {_yes(met['pettingzoo_parallel_step_median_us_max'])} |",
             f"| vector env, 5 inverters, N = 1024 rows, ≥ {_g(t['vector_agent_steps_per_s_at_1024_min'])} agent-steps/s "
             f"| **{_g(meas['vector_agent_steps_per_s_at_1024'])}** agent-steps/s (trials "
             f"{_g(5 * min(v['trial_env_steps_per_s']))}–{_g(5 * max(v['trial_env_steps_per_s']))}) "
             f"| {_yes(met['vector_agent_steps_per_s_at_1024_min'])} |"]
    if scale:
        by = scale["by_size"]
        for n, cap in sorted(scale["targets"]["pettingzoo_step_median_us_max"].items(), key=lambda kv: int(kv[0])):
            if n in by:
                got = by[n]["pettingzoo_auto"]["step_median_us"]
                lines.append(f"| PettingZoo parallel step, {n} agents (synthetic ring), median ≤ {_g(cap)} µs "
                             f"| **{_g(got)} µs** | {_yes(got <= cap)} |")
        for n, floor in sorted(scale["targets"]["vector_agent_steps_per_s_min"].items(), key=lambda kv: int(kv[0])):
            if n in by:
                got = by[n]["vector_auto"]["agent_steps_per_s"]
                lines.append(f"| vector env, {n} inverters (synthetic ring, about "
                             f"{scale['agents_per_vector_step']} agents per step), ≥ {_m(floor)} agent-steps/s "
                             f"| **{_m(got)}** agent-steps/s | {_yes(got >= floor)} |")
    b1, b1024 = envs["breakdown"]["n1"], envs["breakdown"]["n1024"]
    share1, share1024 = b1["pettingzoo_step"]["share"], b1024["vector_step"]["share"]
    lines += ["", f"At 5 inverters and N = 1 the RK4 kernel is {_pct(share1['rk4_step_into'])} of a PettingZoo step "
              f"and the fused observation/reward/failure kernel {_pct(share1['post_step_numba'])}; at N = 1024 the RK4 "
              f"kernel is {_pct(share1024['rk4_step_into'])} of a vector step."]
    if envs.get("quick") or (scale or {}).get("quick"):
        lines += ["", "> **Quick run**: fewer trials and steps, a check that the benchmark runs, not a measurement."]
    return lines


def machine(envs: dict, scale: dict | None) -> list[str]:
    """CPU, versions, the run's start, wall time and load averages."""
    m, la = envs["machine"], envs["load_average_1_5_15"]
    section_loads = [sec["load_after"][0] for sec in (envs["pettingzoo_parallel"], envs["breakdown"])]
    section_loads += [r["load_after"][0] for r in envs["vector"]["mg_envs"].values()]
    section_loads += [r["load_after"][0] for r in envs["kernel"].values()]
    lines = [f"- CPU: `{m['cpu_model']}` (from `/proc/cpuinfo`), `nproc` = {m['nproc']}; numba uses "
             f"{m['numba_threads']} threads (`{envs['first_call']['numba_threading_layer']}` threading layer).",
             f"- {m['platform']}, Python {m['python']}, numpy {m['numpy']}, numba {m['numba']}, gymnasium "
             f"{m['gymnasium']}, pettingzoo {m['pettingzoo']}, mg-envs {m['mg_envs']}.",
             f"- `bench_envs.py` run started {envs['started']}, {envs['wall_time_s']} s wall time"
             f"{' (quick)' if envs.get('quick') else ''}. Load average (1, 5, 15 min): {_load(la['start'])} at the "
             f"start, {_load(la['end'])} at the end; the 1-minute load after each timed section was between "
             f"{min(section_loads):g} and {max(section_loads):g}."]
    if scale:
        ends = [row["load_after"][0] for row in scale["by_size"].values()]
        lines.append(f"- `bench_scale.py` run (`benchmarks/results_scale.json`, sizes "
                     f"{', '.join(map(str, scale['sizes']))}): load average {_load(scale['load_start'])} at the start; "
                     f"the 1-minute load after each size was between {min(ends):g} and {max(ends):g}.")
    return lines


def single(envs: dict) -> list[str]:
    """Single env step latency, resets and the process's first calls."""
    pz, gs = envs["pettingzoo_parallel"], envs["gymnasium_single"]
    rows = [("PettingZoo `parallel_env()` (5 agents)", pz, pz["x_cartpole_unwrapped_median"], pz["x_cartpole_unwrapped_p99"]),
            ("Gymnasium `gym.make(...).unwrapped`", gs["mg_unwrapped"], gs["mg_unwrapped"]["x_cartpole_median"],
             gs["mg_unwrapped"]["x_cartpole_p99"]),
            ("Gymnasium through `gym.make` wrappers", gs["mg_wrapped"], gs["mg_wrapped"]["x_cartpole_median"],
             gs["mg_wrapped"]["x_cartpole_p99"]),
            ("CartPole-v1 unwrapped", gs["cartpole_unwrapped"], 1, 1),
            ("CartPole-v1 through `gym.make` wrappers", gs["cartpole_wrapped"], 1, 1)]
    lines = [f"{pz['trials']} trials × {pz['steps_per_trial']} steps per env.", "",
             "| env | median µs | p99 µs | trial medians µs | reset median µs | ×CartPole median | ×CartPole p99 |",
             "|---|---|---|---|---|---|---|"]
    for name, r, xm, xp in rows:
        s = r["step"]
        lines.append(f"| {name} | {_g(s['median_us'])} | {_g(s['p99_us'])} | {_g(min(s['trial_medians_us']))}–"
                     f"{_g(max(s['trial_medians_us']))} | {_g(r['reset']['median_us'])} | {_g(xm)} | {_g(xp)} |")
    w = gs["wrapper_overhead_us_median"]
    lines += ["", f"The wrappers add {_g(w['mg_envs'])} µs to mg_envs and {_g(w['cartpole'])} µs to CartPole. "
              f"In this process the PettingZoo env's first reset took {_g(pz['first_reset_ms'])} ms and its first "
              f"step {_g(pz['first_step_ms'])} ms."]
    return lines


def vector(envs: dict) -> list[str]:
    """Vector env throughput against CartPole's two vector envs."""
    vec = envs["vector"]
    lines = ["| N | trials × steps | step median ms | step p99 ms | env-steps/s | agent-steps/s | CartPole SyncVectorEnv "
             "env-steps/s | ×Sync (agent-steps) | CartPole native vector env-steps/s | ×native (agent-steps) | "
             "full `reset()` ms |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, r in sorted(vec["mg_envs"].items(), key=lambda kv: int(kv[0])):
        sync, nat = vec["cartpole_sync"].get(n), vec["cartpole_native_vector"].get(n)
        lines.append(
            f"| {n} | {r['trials']} × {r['steps_per_trial']} | {_g(r['step']['median_ms'])} | {_g(r['step']['p99_ms'])} "
            f"| {_g(r['env_steps_per_s'])} | {_g(r['agent_steps_per_s'])} "
            f"| {_g(sync['env_steps_per_s']) if sync else 'not run'} "
            f"| {_g(r['x_cartpole_sync_agent_steps_per_s']) if sync else '-'} "
            f"| {_g(nat['env_steps_per_s'])} | {_g(r['x_cartpole_native_vector_agent_steps_per_s'])} "
            f"| {_g(r['reset_ms'])} |")
    big = max(vec["mg_envs"], key=int)
    lines += ["", f"The process's first step at N = {big} took {_g(vec['mg_envs'][big]['first_step_ms'])} ms."]
    return lines


def kernel(envs: dict) -> list[str]:
    """The RK4 kernel alone against the vector env step."""
    lines = ["| N | kernel | `rk4_step_into` ms (µs/row) | forced serial ms | forced parallel ms | public `rk4_step` ms "
             "| vector step ms | env overhead ms | kernel share |", "|---|---|---|---|---|---|---|---|---|"]
    ks = sorted(envs["kernel"].items(), key=lambda kv: int(kv[0]))
    for n, k in ks:
        lines.append(f"| {n} | {KERNEL_NAMES.get(k['kernel'], k['kernel'])} | {_g(k['rk4_step_into_ms'])} "
                     f"({_g(k['rk4_step_into_us_per_row'])}) | {_g(k['rk4_step_into_serial_ms'])} | "
                     f"{_g(k['rk4_step_into_parallel_ms'])} | {_g(k['rk4_step_ms'])} | {_g(k['vector_step_no_reset_ms'])} "
                     f"| {_g(k['env_overhead_ms'])} | {_pct(k['kernel_share_of_vector_step'])} |")
    par = [(n, k) for n, k in ks if k["forcing_applies"] and k["kernel"] == "blocks_parallel"]
    if par:
        lines += ["", "Forced serial over forced parallel: " + ", ".join(
            f"{_g(k['rk4_step_into_serial_ms'] / k['rk4_step_into_parallel_ms'])}× at N = {n}" for n, k in par)
            + ". The kernel alone would give " + ", ".join(
            f"{_g(k['rk4_step_into_agent_steps_per_s'])} agent-steps/s at N = {n}" for n, k in par) + "."]
    return lines


def breakdown(envs: dict) -> list[str]:
    """Median µs of each part of one step, with its share of the face's step."""
    b1, b2 = envs["breakdown"]["n1"], envs["breakdown"]["n1024"]
    faces = [(b1, "pettingzoo_step", "pettingzoo_infos", "N = 1, PettingZoo step", "us"),
             (b1, "gymnasium_unwrapped_step", "gymnasium_unwrapped_infos", "N = 1, Gymnasium step", "us"),
             (b2, "vector_step", "vector_infos", "N = 1024, vector step", "ms")]

    def cell(value_us, share, unit):
        return f"{_g(value_us)} µs ({_pct(share)})" if unit == "us" else f"{_g(value_us / 1e3)} ms ({_pct(share)})"

    head = "| part | " + " | ".join(f"{t} {cell(b['median_us'][k], 1, u).split(' (')[0]}" for b, k, _, t, u in faces) + " |"
    lines = [head, "|---|---|---|---|"]
    parts = [("`rk4_step_into` (the RK4 kernel, in place)", "rk4_step_into"),
             ("`_post_step_numba` (the observation/reward/failure kernel)", "post_step_numba"),
             ("`core.check_actions`", "check_actions"),
             ("rest of `core.step` (residual)", "rest_of_core_step")]
    for label, key in parts:
        lines.append(f"| {label} | " + " | ".join(cell(b["median_us"][key], b[k]["share"][key], u)
                                                  for b, k, _, _, u in faces) + " |")
    lines.append("| face's own work (face step minus `core.step`) | " + " | ".join(
        cell(b[k]["face_own_work_us"], b[k]["share"]["face_own_work"], u) for b, k, _, _, u in faces) + " |")
    lines.append("| of which the infos | " + " | ".join(
        cell(b[k]["infos_us"], b[k]["share"]["infos"], u) for b, k, _, _, u in faces) + " |")
    lines += ["", f"`core.step` measured {_g(b1['median_us']['core_step'])} µs at N = 1 and "
              f"{_g(b2['median_us']['core_step'] / 1e3)} ms at N = 1024; `core.observations()` after a step "
              f"{_g(b1['median_us']['observations_cached'])} µs (it returns the kernel's cached array)."]
    return lines


def memory(envs: dict) -> list[str]:
    """Bytes per row of the core's arrays, tracemalloc and resident memory."""
    mem = envs["memory"]
    by_size: dict[int, list[str]] = {}
    for name, nbytes in mem["core_array_bytes_per_row_by_name"].items():
        by_size.setdefault(nbytes, []).append(f"`{name}`")
    sizes = "; ".join(f"{b} B each: {', '.join(names)}" for b, names in sorted(by_size.items(), reverse=True))
    grow_mb = mem["subprocess_peak_rss_mb"] - mem["subprocess_rss_before_env_mb"]
    return [f"- **NumPy arrays** of the core: **{_g(mem['core_array_bytes_per_row'])} bytes per row** ({sizes}).",
            f"- **With the Python objects** (the per-row lists {', '.join(f'`{n}`' for n in mem['core_per_row_python_lists'])}): "
            f"tracemalloc counts **{_g(mem['traced_bytes_per_row_after_create_and_reset'])} B per row** after creation "
            f"and reset ({_g(mem['traced_bytes_per_row_after_create_and_reset'] * mem['num_envs'] / 1e6)} MB at "
            f"N = {mem['num_envs']}).",
            f"- **One step** allocates at most {_g(mem['step_transient_peak_bytes_per_row'])} B per row of temporaries.",
            f"- **Resident memory** (`VmRSS`/`VmHWM`): {_g(mem['subprocess_rss_before_env_mb'])} MB before the env "
            f"(Python, numpy, gymnasium, pettingzoo, numba and the loaded kernels), peak "
            f"{_g(mem['subprocess_peak_rss_mb'])} MB: {_g(grow_mb)} MB or {_g(mem['rss_growth_per_row_bytes'])} B per "
            f"row for the env. The whole benchmark process peaked at {_g(envs['peak_rss_mb_this_process'])} MB."]


def import_cost(envs: dict) -> list[str]:
    """``import mg_envs`` time and the heavy-module check."""
    im = envs["import"]
    heavy = ", ".join(im["heavy_modules_checked"])
    verdict = (f"does not import {heavy}, and neither does creating and stepping the three faces"
               if im["ok"] else f"imports {', '.join(im['heavy_imported_by_import'] + im['heavy_imported_after_create_and_step'])}")
    return [f"`import mg_envs` takes {_g(im['import_mg_envs_ms_median'])} ms in a fresh interpreter (median of "
            f"{im['runs']}), {_g(im['import_mg_envs_after_deps_ms_median'])} ms on top of numpy + gymnasium + "
            f"pettingzoo ({_g(im['import_numpy_gymnasium_pettingzoo_ms_median'])} ms). The import "
            f"{'loads' if im['numba_imported_by_import_mg_envs'] else 'does not load'} numba. Check "
            f"`{'ok' if im['ok'] else 'failed'}`: `import mg_envs` {verdict}."]


def scale_block(scale: dict | None) -> list[str]:
    """The size sweep's table (``bench_scale.markdown_table``) with its run's trials."""
    if not scale:
        return ["No size sweep in the results files: run `benchmarks/bench_scale.py --out benchmarks/results_scale.json`."]
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_scale import markdown_table  # noqa: PLC0415  (imports the package: only when there is a sweep)

    first = next(iter(scale["by_size"].values()))
    return [f"{first['pettingzoo_auto']['trials']} trials per size; medians over trials.", "", markdown_table(scale)]


def _fmt_err(x: float) -> str:
    return f"{x:.1e} V"


def rk4(envs: dict) -> list[str]:
    """Max voltage error against the reference run and the kernel's cost per row, per substep setting."""
    acc = envs["rk4_accuracy"]
    lines = [f"Reference substep {acc['reference_substep_s'] * 1e3:g} ms, first {acc['horizon_s']:g} s, scenarios "
             f"{', '.join(f'`{s}`' for s in acc['scenarios'])}; the worst scenario of each column is named.", "",
             "| substep | preset | substeps per 0.1 s | max error, u = 0 | fixed action | redrawn every step | µs/row "
             "(`rk4_step_into`, 256 rows) |", "|---|---|---|---|---|---|---|"]
    for s in acc["settings"]:
        label = "**auto (default)**" if s["max_substep_s"] == "auto" else f"{1e3 * float(s['max_substep_s']):g} ms"
        if s.get("is_default") and s["max_substep_s"] != "auto":
            label += " (default)"
        for preset, r in s["by_preset"].items():
            errs = " | ".join(f"{_fmt_err(r['max_err_v_' + a])} (`{r['worst_scenario_' + a]}`)"
                              for a in acc["action_patterns"])
            lines.append(f"| {label} | {preset} | {r['substeps_per_0.1s_step']} | {errs} | "
                         f"{_g(r['rk4_step_into_serial_us_per_row_256_rows'])} |")
    return lines


def blocks(envs: dict, scale: dict | None) -> dict[str, list[str]]:
    """Every block's lines, by key (:data:`BLOCKS`)."""
    return {"envs-summary": summary(envs, scale), "envs-machine": machine(envs, scale),
            "envs-single": single(envs), "envs-vector": vector(envs), "envs-kernel": kernel(envs),
            "envs-breakdown": breakdown(envs), "envs-memory": memory(envs),
            "envs-import": import_cost(envs), "envs-scale": scale_block(scale), "envs-rk4": rk4(envs)}


def replace_block(text: str, key: str, lines: list[str], source: str) -> str:
    """``text`` with the block of ``key`` replaced by ``lines``; ValueError naming the file if absent."""
    start = f"<!-- generated:{key} -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(END), re.S)
    if len(pattern.findall(text)) != 1:
        raise ValueError(f"{source}: expected exactly one {start} ... {END} block")
    return pattern.sub(lambda _: "\n".join([start, *lines, END]), text)


def render(text: str, envs: dict, scale: dict | None, source: str = "docs/performance.md") -> str:
    """``text`` (the page) with every block of :data:`BLOCKS` regenerated."""
    for key, lines in blocks(envs, scale).items():
        text = replace_block(text, key, lines, source)
    return text


def update(envs_path: Path, scale_path: Path | None, doc: Path, check: bool = False) -> int:
    """Rewrite ``doc`` from the results files (or, with ``check``, exit status 1 if it is stale)."""
    for path in (envs_path, scale_path, doc):
        if path is not None and not path.is_file():
            raise SystemExit(f"{path} does not exist")
    envs = json.loads(envs_path.read_text())
    scale = json.loads(scale_path.read_text()) if scale_path is not None else envs.get("scale")
    old = doc.read_text()
    new = render(old, envs, scale, str(doc))
    if check:
        print(f"out of date: {doc}" if new != old else "up to date")
        return int(new != old)
    doc.write_text(new)
    print(f"updated: {doc}" if new != old else f"{doc}: already up to date")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=Path, default=ROOT / "benchmarks" / "results_envs.json")
    ap.add_argument("--scale", type=Path, default=ROOT / "benchmarks" / "results_scale.json",
                    help="bench_scale.py's results; 'none' to use the 'scale' entry of --envs")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "performance.md")
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if the page is out of date")
    args = ap.parse_args(argv)
    scale = None if str(args.scale) == "none" else args.scale
    return update(args.envs, scale, args.doc, args.check)


if __name__ == "__main__":
    raise SystemExit(main())
