"""The ``sb3-training`` block (docs/agents.md and docs/scale-out.md), written from ``bench_training.py``'s results.

:func:`markdown` renders a ``benchmarks/results_training.json``; ``benchmarks/update_docs.py``
calls it, ``python benchmarks/bench_training.py --docs-from FILE`` rewrites the blocks with it.
"""

from __future__ import annotations


def _k(x: float) -> str:
    return f"{x:,.0f}"


def markdown(r: dict) -> list[str]:
    """The ``sb3-training`` block (docs/agents.md and docs/scale-out.md) from this script's JSON."""
    s, lean = r["shipped_shared"], r["lean"]
    head = lean[r["headline"]]
    hs = head["settings"]
    default = lean["default"]
    lo, hi = s["trial_range_agent_steps_per_s"]
    hlo, hhi = head["trial_range_agent_steps_per_s"]
    la = r["load_average_1_5_15"][0], r["load_average_end"][0]
    lines = [f"From `benchmarks/results_training.json` (`benchmarks/bench_training.py`, {r['generated']}; "
             f"{r['nproc']} cores, torch {r['torch']}, load average {la[0]:g} at the start and {la[1]:g} at the end; "
             "PPO on the randomized training split of the paper grid).", ""]
    if r.get("quick"):
        lines += ["> **Quick run**: short trials, a check that the benchmark runs, not a measurement.", ""]
    lines += [f"SB3 PPO training with the shipped settings (SB3's own `learn`, `python -m agents.train --trainer sb3`: "
              f"{s['n_grids']} grids, {s['n_envs']} SB3 envs, n_steps {s['n_steps']}, minibatch {s['batch_size']}, "
              f"{s['n_epochs']} epochs): **{_k(s['trial_median_agent_steps_per_s'])} agent-steps/s**, the median of "
              f"{len(s['trials'])} trials of {_k(s['trial_agent_steps'])} agent-steps (collection + update; range "
              f"{_k(lo)}–{_k(hi)}). The lean loop (`agents.lean_ppo`, the default of `python -m agents.train`) at the "
              f"same settings: {_k(default['trial_median_agent_steps_per_s'])} agent-steps/s; with MLPs of "
              f"{hs['net_arch'].replace(',', '-')}, {hs['n_epochs']} epochs, minibatches of {hs['batch_size']} and "
              f"{hs['n_grids']} grids × {hs['n_steps']} steps (`{r['headline']}`): "
              f"**{_k(head['trial_median_agent_steps_per_s'])} agent-steps/s** (median of {len(head['trials'])} "
              f"trials of {_k(head['trial_agent_steps'])}, range "
              f"{_k(hlo)}–{_k(hhi)}; target {_k(r['target_agent_steps_per_s'])}: "
              f"{'met' if r['headline_met'] else 'not met'}).", ""]
    lines += ["Where the time goes in SB3's loop, µs per agent-step (all trials):", "",
              "| part | µs per agent-step |", "|---|---|"]
    for part, us in s["us_per_agent_step"].items():
        lines.append(f"| {part} | {us:.2f} |")
    lines.append(f"| **total** | **{s['us_per_agent_step_total']:.2f}** |")
    lines += ["", f"The knobs: up to `{r['headline']}` each row changes one thing of the row above it, after it one "
              f"thing of `{r['headline']}` (`central_default`: of `default`). Agent-steps/s (median of the trials, range), µs per agent-step by part "
              "(env: simulator and VecEnv arrays; inference: the policy's forward pass and the action noise; "
              "rollout: buffer and GAE; update: every epoch), and the update's cost per sample and epoch.", "",
              "| configuration | change | agent-steps/s | env | inference | rollout | update | update per sample-epoch "
              "| gradient steps per rollout |", "|---|---|---|---|---|---|---|---|---|"]
    for name, c in lean.items():
        p = c["us_per_agent_step"]
        lo_, hi_ = c["trial_range_agent_steps_per_s"]
        lines.append(f"| `{name}` | {c['change']} | {_k(c['trial_median_agent_steps_per_s'])} ({_k(lo_)}–{_k(hi_)}) | "
                     f"{p['env']:.2f} | {p['inference']:.2f} | {p['rollout']:.2f} | {p['update']:.2f} | "
                     f"{c['update_us_per_sample_epoch']:.2f} | {c['gradient_steps_per_rollout']} |")
    e = r["env_only"]
    ep = e["us_per_agent_step"]
    lines += ["", f"The VecEnv alone (zero actions, {e['n_envs']} agents per step, `step_arrays`): "
              f"{_k(e['agent_steps_per_s'])} agent-steps/s; µs per agent-step: simulator step "
              f"{ep['simulator_step']:.2f}, resets (a random scenario drawn and compiled per ended row) "
              f"{ep['resets']:.2f}, observation assembly {ep['observation_assembly']:.2f}, other {ep['other']:.2f}."]
    m = r["micro"]
    gs = m["ppo_gradient_step"]
    lines += ["", f"Operations alone (CPU time): tanh {m['torch_tanh_ns_per_element']:.2f} ns per element in torch, "
              f"{m['numba_tanh_ns_per_element']:.2f} with `agents.fast_tanh` (a multiplication: "
              f"{m['mul_ns_per_element']:.2f}; largest difference {m['numba_tanh_max_abs_error']:.1e}); Adam's step for "
              f"the policy's parameters {m['adam_for_loop_us_per_step']:.0f} µs (for-loop), "
              f"{m['adam_foreach_us_per_step']:.0f} (foreach), {m['adam_fused_us_per_step']:.0f} (fused); one PPO "
              "gradient step: " + ", ".join(f"{v['us_per_gradient_step']:,.0f} µs at {k}"
                                            for k, v in gs.items()) + " samples per minibatch."]
    for prof in r["update_profile"]:
        st = prof["settings"]
        lines += ["", f"The update under torch's profiler (minibatch {st['batch_size']}, {st['n_epochs']} epochs, "
                  f"MLPs {st['net_arch'].replace(',', '-')}), µs per sample and epoch: " + ", ".join(
                      f"{k} {v:.2f}" for k, v in prof["us_per_sample_epoch"].items())
                  + f"; the wall clock under the profiler {prof['wall_us_per_sample_epoch_under_profiler']:.2f} (the rest: "
                  "Python, the numba tanh's kernel, the profiler)."]
    if r.get("learning"):
        lines += ["", f"What the knobs cost in learning: the deterministic actor's mean return (training reward, per "
                  "inverter; higher is better) on 32 fixed episodes of `random_test` and on `load_step`, after "
                  f"{_k(next(iter(r['learning'].values()))['agent_steps'])} agent-steps, mean ± 95 % CI over "
                  f"{next(iter(r['learning'].values()))['random_test_return']['n']} seeds:", "",
                  "| run | random_test return | load_step return | training wall time (s) |", "|---|---|---|---|"]
        for name, lr in r["learning"].items():
            a, b, w = lr["random_test_return"], lr["load_step_return"], lr["wall_s"]
            lines.append(f"| `{name}` ({lr['loop']} loop) | {a['mean']:.3g} ± {a['ci95']:.2g} | "
                         f"{b['mean']:.3g} ± {b['ci95']:.2g} | {w['mean']:.0f} ± {w['ci95']:.2g} |")
    return lines
