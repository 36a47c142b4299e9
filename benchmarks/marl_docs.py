"""The ``marl-throughput`` block of docs/marl.md, written from ``bench_marl.py``'s results.

:func:`table` renders the throughput table of a ``benchmarks/results_marl.json`` (and the SB3
training row from ``benchmarks/results_training.json``); ``benchmarks/update_docs.py`` calls it,
``python benchmarks/bench_marl.py --table-from FILE`` prints it.
"""

from __future__ import annotations


def _f(x) -> str:
    return "-" if x is None else f"{x:,.0f}"


def _wrapper_cell(row: dict) -> str:
    if "agent_steps_per_s" in row:
        return _f(row["agent_steps_per_s"])
    return "skipped (not installed)" if "skipped" in row else f"fails: `{row['error'][:120]}`"


def table(res: dict, training: dict | None = None) -> str:
    """The docs' block: the throughput table of a results file (and SB3 training from ``training``)."""
    e = res["env_step"]
    sb3, trl = e["sb3_vecenv"], e["torchrl_env"]
    lo = lambda s: "{:,.0f}–{:,.0f}".format(*s["range_agent_steps_per_s"])  # noqa: E731
    lines = [
        f"Paper grid, `{res['scenario']}`, random policy, {e['grids']} grids x {e['agents']} inverters, torch on one "
        f"thread; {len(trl['trials'])} alternating trials of {e['steps_per_trial']} steps per env path (median, range):",
        "",
        "| path | agent-steps/s |",
        "|---|---|",
        f"| batched TorchRL env (`agents.torchrl_env`: uniform actions, `step_and_maybe_reset`) | "
        f"{_f(trl['median_agent_steps_per_s'])} ({lo(trl)}) |",
        f"| SB3 VecEnv (`agents.shared_vec_env`) | {_f(sb3['median_agent_steps_per_s'])} ({lo(sb3)}) |",
        f"| batched TorchRL env under TorchRL's collector (`RandomPolicy`) | "
        f"{_f(res['torchrl_collector']['agent_steps_per_s'])} |",
    ]
    names = {"torchrl_pettingzoo_wrapper": "TorchRL `PettingZooWrapper` under a collector (one env)",
             "tianshou_pettingzoo_env": "Tianshou 2 `PettingZooEnv` (AEC), `DummyVectorEnv` of 8, collector",
             "supersuit_sb3_vecenv": "SuperSuit vector env as an SB3 VecEnv (64 copies)",
             "skrl_pettingzoo_wrapper": "skrl PettingZoo wrapper",
             "skrl_pettingzoo_wrapper_with_spaces": "skrl PettingZoo wrapper, the env given `observation_spaces` / "
                                                    "`action_spaces` by a subclass"}
    for key, name in names.items():
        if key not in res["wrappers"]:  # the subclass row of results measured before the env had the dicts
            continue
        row = res["wrappers"][key]
        where = " (in BenchMARL's venv)" if row.get("venv") == "benchmarl" else ""
        lines.append(f"| {name}{where} | {_wrapper_cell(row)} |")
    lines += ["", f"The batched TorchRL env steps **{e['ratio_torchrl_to_sb3']:.2f}x** the SB3 VecEnv's agent-steps/s "
              f"in the same run (target at least {e['target_ratio']:g})."]
    m = res["mappo"]
    lines += ["", "Training, collection and update together:", "", "| trainer | agent-steps/s |", "|---|---|",
              f"| MAPPO on the batched TorchRL env (`python -m agents.mappo`, {m['args']['n_envs']} grids, "
              f"{m['args']['n_steps']} steps, minibatch {m['args']['minibatch']}, {m['args']['epochs']} epochs) | "
              f"{_f(m['agent_steps_per_s'])} |"]
    b = res["benchmarl"]
    if "batched_env" in b:
        for key, what in (("batched_env", "the batched env"), ("pettingzoo_wrapper", "TorchRL's `PettingZooWrapper` in a SerialEnv")):
            r = b[key]
            lines.append(f"| BenchMARL {b['benchmarl']} MAPPO on {what} (torchrl {b['torchrl']}, {r['rows']} grids x "
                         f"{r['frames_per_batch'] // r['rows']} steps, MLPs 64-64; collection alone: "
                         f"{_f(r['collection_agent_steps_per_s'])}) | {_f(r['agent_steps_per_s'])} |")
    else:
        lines.append(f"| BenchMARL MAPPO | {b.get('skipped') or 'fails: ' + b['error'][:120]} |")
    if training is not None:
        s = training["shipped_shared"]
        lines.append(f"| SB3 PPO (`python -m agents.train`, from `benchmarks/results_training.json`, "
                     f"{training['generated']}) | {_f(s['trial_median_agent_steps_per_s'])} |")
    la0, la1 = res["load_average_start"], res["load_average_end"]
    v = res["versions"]
    lines += ["", f"`benchmarks/bench_marl.py`, {res['generated']}{' (--quick)' if res['quick'] else ''}: torch "
              f"{v['torch']}, torchrl {v['torchrl']}, {res['nproc']} cores, load average (1 min) {la0[0]:g} at the "
              f"start, {la1[0]:g} at the end."]
    return "\n".join(lines)
