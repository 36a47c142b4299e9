"""The env runners of the environment benchmark (``bench_envs.py``): PettingZoo, Gymnasium, vector envs.

A runner creates, resets and warms up one env and returns (info, trial); trial(steps) times
``steps`` steps and returns (step ns array, reset ns list). :func:`run_interleaved` runs the
trials of the runners it compares in turn, so that mg_envs and CartPole see the same machine load.
"""

from __future__ import annotations

import gc

import numpy as np

from benchmarks.envs_timing import latency_stats, now_ns



def pettingzoo_runner(seed: int):
    """ParallelEnv (5 agents, default T_s and RK4 substep), pre-generated random action dicts."""
    from mg_envs.microgrid_v0 import parallel_env

    t0 = now_ns()
    env = parallel_env()
    create_ns = now_ns() - t0
    agents = env.possible_agents
    pool = np.random.default_rng(seed).uniform(-1, 1, (1000, len(agents), 1)).astype(np.float32)
    dicts = [{a: pool[k, i] for i, a in enumerate(agents)} for k in range(len(pool))]
    t0 = now_ns()
    env.reset(seed=seed)
    first_reset_ns = now_ns() - t0
    t0 = now_ns()
    env.step(dicts[0])
    first_step_ns = now_ns() - t0
    for k in range(300):  # warm-up, through at least two episode ends
        if not env.agents:
            env.reset()
        env.step(dicts[k % len(dicts)])
    k = [0]

    def trial(steps):
        out, resets = np.empty(steps), []
        for j in range(steps):
            if not env.agents:
                t0 = now_ns()
                env.reset()
                resets.append(now_ns() - t0)
            act = dicts[k[0] % len(dicts)]
            k[0] += 1
            t0 = now_ns()
            env.step(act)
            out[j] = now_ns() - t0
        return out, resets

    core = env.core
    info = {"agents": len(agents), "control_period_s": core.dt, "rk4_substeps": core.n_sub,
            "substep_s": round(core.dt / core.n_sub, 6), "max_cycles": core.max_cycles,
            "create_ms": round(create_ns / 1e6, 3), "first_reset_ms": round(first_reset_ns / 1e6, 3),
            "first_step_ms": round(first_step_ns / 1e6, 3)}
    return info, trial


def gym_runner(env, actions, seed: int):
    """A single Gymnasium env with pre-generated actions."""
    t0 = now_ns()
    env.reset(seed=seed)
    first_reset_ns = now_ns() - t0
    t0 = now_ns()
    _, _, term, trunc, _ = env.step(actions[0])
    first_step_ns = now_ns() - t0
    done = [term or trunc]
    for k in range(300):
        if done[0]:
            env.reset()
        _, _, term, trunc, _ = env.step(actions[k % len(actions)])
        done[0] = term or trunc
    k = [0]

    def trial(steps):
        out, resets = np.empty(steps), []
        for j in range(steps):
            if done[0]:
                t0 = now_ns()
                env.reset()
                resets.append(now_ns() - t0)
            act = actions[k[0] % len(actions)]
            k[0] += 1
            t0 = now_ns()
            _, _, term, trunc, _ = env.step(act)
            out[j] = now_ns() - t0
            done[0] = term or trunc
        return out, resets

    info = {"env": str(env), "first_reset_ms": round(first_reset_ns / 1e6, 3),
            "first_step_ms": round(first_step_ns / 1e6, 3)}
    return info, trial


def vector_runner(make, n: int, actions, seed: int):
    """A vector env with pre-generated batched actions; autoresets stay inside the step (as in training)."""
    t0 = now_ns()
    env = make(n)
    create_ns = now_ns() - t0
    t0 = now_ns()
    env.reset(seed=seed)
    reset_ns = now_ns() - t0
    t0 = now_ns()
    env.step(actions[0])
    first_step_ns = now_ns() - t0
    for j in range(1, 4):
        env.step(actions[j % len(actions)])
    k = [0]

    def trial(steps):
        out = np.empty(steps)
        for j in range(steps):
            act = actions[k[0] % len(actions)]
            k[0] += 1
            t0 = now_ns()
            env.step(act)
            out[j] = now_ns() - t0
        return out, []

    info = {"num_envs": n, "create_ms": round(create_ns / 1e6, 3), "reset_ms": round(reset_ns / 1e6, 3),
            "first_step_ms": round(first_step_ns / 1e6, 3)}
    return info, trial, env


def run_interleaved(trials_by_name: dict, trials: int, steps: dict) -> dict:
    """Trial t of every runner, then trial t + 1 of every runner, ...: (step arrays, resets, medians)."""
    got = {name: ([], [], []) for name in trials_by_name}
    for _ in range(trials):
        for name, trial in trials_by_name.items():
            gc.collect()
            out, resets = trial(steps[name])
            got[name][0].append(out)
            got[name][1].extend(resets)
            got[name][2].append(np.median(out))
    return got


def single_result(info: dict, got, trials: int, steps: int) -> dict:
    step_ns, reset_ns, medians = got
    return info | {"trials": trials, "steps_per_trial": steps,
                   "step": latency_stats(np.concatenate(step_ns), "us", medians),
                   "reset": latency_stats(reset_ns, "us") if reset_ns else None}


def vector_result(info: dict, got, trials: int, steps: int, agents: int) -> dict:
    step_ns, _, medians = got
    rates = [info["num_envs"] * steps / (t.sum() / 1e9) for t in step_ns]
    rate = float(np.median(rates))
    return info | {"trials": trials, "steps_per_trial": steps,
                   "step": latency_stats(np.concatenate(step_ns), "ms", medians),
                   "env_steps_per_s": round(rate, 1), "agent_steps_per_s": round(rate * agents, 1),
                   "trial_env_steps_per_s": [round(float(r), 1) for r in rates]}


def mg_vector_steps(n: int, max_cycles: int, quick: bool) -> tuple[int, int]:
    """(trials, steps per trial): whole episodes (max_cycles + 1 steps incl. the autoreset step)."""
    ep = max_cycles + 1
    episodes = {1: 10, 64: 5}.get(n, 1)
    trials = {1: 5, 64: 5, 1024: 7, 4096: 3}[n]
    if quick:
        trials = {1: 2, 64: 2, 1024: 2, 4096: 1}[n]
        episodes = {1: 5, 64: 2}.get(n, 1)
    return trials, ep * episodes
