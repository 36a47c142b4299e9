#!/usr/bin/env python
"""PPO training throughput on the paper grid (collection + update), where its time goes, and what each knob buys.

Run from the repository root::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_training.py --out benchmarks/results_training.json
    PYTHONPATH=. python benchmarks/bench_training.py --quick --out /tmp/results_training.json   # a smoke test
    PYTHONPATH=. python benchmarks/bench_training.py --docs-from benchmarks/results_training.json  # the docs block only

One JSON object goes to stdout (and ``--out``), progress to stderr; benchmarks print numbers,
they never assert. Everything trains PPO on the randomized training split of the paper grid
with the settings of ``python -m agents.train`` unless a row says otherwise (the training
reward with R = 0.2, initial log-std -1.5, gamma 0.98, Adam at 3e-4; 64 grids x 5 inverters,
rollouts of 64 steps, minibatches of 2048, 10 epochs, MLPs of 64-64). What it measures:

* ``micro``: the operations the profile pointed at, each alone: torch's tanh against the numba
  tanh of :mod:`agents.fast_tanh` (ns per element), Adam's step for the policy's parameters
  (for-loop, foreach, fused), and one PPO gradient step against the minibatch size.
* ``env_only``: the VecEnv stepped with zero actions through ``step_arrays`` (no SB3 dicts),
  split into the simulator's step, the resets of the rows whose episode ended (a new random
  scenario drawn and compiled for each), and the observation's assembly.
* ``shipped_shared``: SB3's own ``learn`` (``--trainer sb3``) at those settings, the loop the
  shipped checkpoints were trained with: ``--trials`` trials of ``--trial-steps`` agent-steps
  each (one long run, timed chunk by chunk after a warm-up rollout), and where each microsecond
  per agent-step goes (timers around the simulator, the VecEnv's info dicts, VecMonitor, the
  policy's forward pass, SB3's collection loop, the rollout buffer, GAE and the update).
* ``lean``: the lean loop (:mod:`agents.lean_ppo`) in a ladder of configurations, each changing
  one knob of the one before (torch's tanh -> the numba tanh -> fewer epochs -> larger
  minibatches -> more grids per step), then single changes of the last (torch threads, network
  size, centralised critic): agent-steps per second over ``--knob-trials`` trials of
  ``--knob-steps`` (the headline configuration, ``headline``, over ``--trials`` x
  ``--trial-steps`` like SB3), split into env, inference, rollout bookkeeping and update, and
  the update's cost per sample and epoch.
* ``update_profile``: one rollout's update under torch's profiler, its self time grouped into
  matrix products, tanh, the optimizer and gradient clipping, copies and indexing, and the rest
  (µs per sample and epoch), for the default and the headline configurations.
* ``learning``: what a knob costs in learning: the deterministic actor's mean return (training
  reward, per inverter) on 32 fixed episodes of ``random_test`` and on ``load_step`` after
  ``--learn-steps`` agent-steps, over ``--learn-seeds`` seeds with 95 % confidence intervals,
  for SB3's loop, the lean loop at the same settings and the headline configuration.

Every entry records the load average when it ended; the machine's load is part of every figure.
The ``micro`` and ``update_profile`` sections live in ``training_profile.py``, the docs block's
writer in ``training_docs.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from agents.train import TrainArgs  # noqa: E402
from benchmarks.training_profile import micro, update_profile  # noqa: E402

#: the issue's target: agent-steps/s of PPO training end to end on 2 cores
TARGET_AGENT_STEPS_PER_S = 100_000.0
HEADLINE = "net32_e2_mb4096_g128"


def log(msg: str) -> None:
    print(f"[bench_training {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def ci95(values) -> dict:
    """Mean and the half-width of its 95 % confidence interval (Student's t)."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")
    return {"mean": float(v.mean()), "ci95": half, "n": int(len(v)), "values": [float(x) for x in v]}


# ----------------------------------------------------------------------------- timers
class Timers:
    """Accumulated wall time of wrapped methods (a key per method), removable."""

    def __init__(self):
        self.s: dict[str, float] = {}
        self._undo = []

    def wrap(self, owner, name: str, key: str) -> None:
        original = getattr(owner, name)
        acc = self.s
        acc.setdefault(key, 0.0)

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return original(*a, **k)
            finally:
                acc[key] += time.perf_counter() - t0

        had = name in vars(owner)
        setattr(owner, name, timed)
        self._undo.append((owner, name, original if had else None))

    def reset(self) -> None:
        for k in self.s:
            self.s[k] = 0.0

    def remove(self) -> None:
        for owner, name, original in reversed(self._undo):
            if original is None:
                delattr(owner, name)
            else:
                setattr(owner, name, original)
        self._undo.clear()


def env_only(grids: int, steps: int) -> dict:
    from agents.shared_vec_env import MicrogridCore, SharedPolicyVecEnv

    env = SharedPolicyVecEnv(grids, scenario="random", reward_weights={"r": 0.2})
    env.seed(0)
    env.reset()
    zero = np.zeros(env.num_envs, np.float32)
    for _ in range(110):
        env.step_arrays(zero)
    timers = Timers()
    timers.wrap(MicrogridCore, "step", "simulator_step")
    timers.wrap(MicrogridCore, "reset_rows", "resets")
    timers.wrap(SharedPolicyVecEnv, "_obs", "observation_assembly")
    try:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            env.step_arrays(zero)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    finally:
        timers.remove()
    n = steps * env.num_envs
    parts = {k: 1e6 * v / n for k, v in timers.s.items()}
    parts["other"] = 1e6 * wall / n - sum(parts.values())
    return {"n_grids": grids, "n_envs": env.num_envs, "agent_steps": n, "agent_steps_per_s": n / wall,
            "agent_steps_per_cpu_s": n / cpu, "us_per_agent_step": parts, "load_after": load()}


def _trial_stats(rates: list[float]) -> dict:
    return {"trial_median_agent_steps_per_s": float(np.median(rates)),
            "trial_range_agent_steps_per_s": [float(min(rates)), float(max(rates))]}


# ----------------------------------------------------------------------------- SB3's loop
def bench_sb3(args: TrainArgs, trials: int, trial_steps: int) -> dict:
    import torch
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.vec_env import VecMonitor
    from stable_baselines3.ppo import PPO

    from agents.shared_vec_env import MicrogridCore, SharedPolicyVecEnv
    from agents.train import make_env, make_model

    torch.set_num_threads(args.torch_threads)
    env = make_env(args)
    model = make_model(args, env)
    per_rollout = args.n_steps * env.num_envs
    model.learn(per_rollout)  # warm-up: numba, torch
    timers = Timers()
    for owner, name, key in ((MicrogridCore, "step", "env.simulator_step"), (MicrogridCore, "reset_rows", "env.resets"),
                             (SharedPolicyVecEnv, "_obs", "env.observation_assembly"),
                             (SharedPolicyVecEnv, "step_wait", "vecenv_total"), (VecMonitor, "step_wait", "vecmonitor_total"),
                             (RolloutBuffer, "add", "rollout.buffer_add"),
                             (RolloutBuffer, "compute_returns_and_advantage", "rollout.gae"),
                             (PPO, "train", "update"), (PPO, "collect_rollouts", "collect_total")):
        timers.wrap(owner, name, key)
    timers.wrap(model.policy, "forward", "inference.policy_forward")
    timers.wrap(model.policy, "predict_values", "inference.truncation_values")
    rates, cpu_rates = [], []
    try:
        for k in range(trials):
            w0, c0 = time.perf_counter(), time.process_time()
            model.learn(trial_steps, reset_num_timesteps=False)
            rates.append(trial_steps / (time.perf_counter() - w0))
            cpu_rates.append(trial_steps / (time.process_time() - c0))
            log(f"  SB3 trial {k + 1}/{trials}: {rates[-1]:,.0f} agent-steps/s (load {load()[0]})")
    finally:
        timers.remove()
    n = trials * trial_steps
    t = {k: 1e6 * v / n for k, v in timers.s.items()}
    # the parts, exclusive: what each wrapper holds minus what it wraps
    parts = {
        "env: simulator step": t["env.simulator_step"],
        "env: resets (random scenario drawn and compiled)": t["env.resets"],
        "env: observation assembly": t["env.observation_assembly"],
        "VecEnv: per-env info dicts": t["vecenv_total"] - t["env.simulator_step"] - t["env.resets"]
        - t["env.observation_assembly"],
        "VecMonitor": t["vecmonitor_total"] - t["vecenv_total"],
        "inference: policy forward": t["inference.policy_forward"],
        "inference: values at truncations (one call per env)": t["inference.truncation_values"],
        "rollout: buffer add": t["rollout.buffer_add"],
        "rollout: SB3 collection loop (tensors, clipping, callbacks)": t["collect_total"] - t["vecmonitor_total"]
        - t["inference.policy_forward"] - t["inference.truncation_values"] - t["rollout.buffer_add"]
        - t["rollout.gae"],
        "rollout: GAE": t["rollout.gae"],
        "update": t["update"],
    }
    total = sum(parts.values())
    return {"loop": "sb3", "settings": _settings(args), "n_envs": env.num_envs, "n_grids": args.n_grids,
            "n_steps": args.n_steps, "batch_size": args.batch_size, "n_epochs": args.n_epochs,
            "trial_agent_steps": trial_steps, "trials": [{"agent_steps_per_s": r, "agent_steps_per_cpu_s": c}
                                                         for r, c in zip(rates, cpu_rates)],
            **_trial_stats(rates), "us_per_agent_step": parts, "us_per_agent_step_total": total,
            "update_us_per_sample_epoch": t["update"] / args.n_epochs, "load_after": load()}


def _settings(args: TrainArgs) -> dict:
    keep = ("n_grids", "n_steps", "batch_size", "n_epochs", "net_arch", "critic", "torch_threads", "learning_rate")
    return {k: v for k, v in asdict(args).items() if k in keep}


# ----------------------------------------------------------------------------- the lean loop
def lean_configs(base: TrainArgs) -> dict[str, tuple[TrainArgs, bool, str]]:
    """name -> (args, numba tanh, what changed); the ladder first, then single changes of its last rung."""
    net32 = replace(base, net_arch="32,32")
    e4 = replace(net32, n_epochs=4)
    e2 = replace(net32, n_epochs=2)
    mb = replace(e2, batch_size=4096)
    head = replace(mb, n_grids=128, n_steps=32)
    return {
        "torch_tanh": (base, False, "lean loop at the shipped settings, torch's tanh"),
        "default": (base, True, "+ numba tanh (python -m agents.train's default)"),
        "net32": (net32, True, "+ MLPs of 32-32 instead of 64-64"),
        "net32_e4": (e4, True, "+ 4 epochs instead of 10"),
        "net32_e2": (e2, True, "+ 2 epochs"),
        "net32_e2_mb4096": (mb, True, "+ minibatches of 4096"),
        HEADLINE: (head, True, "+ 128 grids x 32 steps per rollout (the same 20,480 agent-steps)"),
        "net32_e2_mb4096_g256": (replace(head, n_grids=256, n_steps=16), True, "256 grids x 16 steps instead"),
        "net64_e2_mb4096_g128": (replace(head, net_arch="64,64"), True, "MLPs of 64-64 instead"),
        "threads2_" + HEADLINE: (replace(head, torch_threads=2), True, "torch on 2 threads instead of 1"),
        "central_default": (replace(base, critic="central"), True, "the default with the centralised critic"),
    }


def bench_lean(args: TrainArgs, fast_tanh: bool, trials: int, trial_steps: int) -> dict:
    import torch

    from agents.lean_ppo import LeanPPO
    from agents.shared_vec_env import SharedPolicyVecEnv
    from agents.train import make_model

    torch.set_num_threads(args.torch_threads)
    env = SharedPolicyVecEnv(args.n_grids, global_state=args.critic == "central", scenario=args.scenario,
                             preset=args.preset_name, reward_weights={"r": args.r_weight})
    env.seed(args.seed)
    model = make_model(args, env)
    lean = LeanPPO(model, env, seed=args.seed, fast_tanh=fast_tanh)
    per_rollout = args.n_steps * env.num_envs
    lean.learn(per_rollout)  # warm-up
    for k in lean.timing:
        lean.timing[k] = 0.0
    rates, cpu_rates = [], []
    for _ in range(trials):
        s0 = model.num_timesteps
        w0, c0 = time.perf_counter(), time.process_time()
        lean.learn(trial_steps)
        steps = model.num_timesteps - s0
        rates.append(steps / (time.perf_counter() - w0))
        cpu_rates.append(steps / (time.process_time() - c0))
    n = model.num_timesteps - per_rollout
    parts = {k: 1e6 * v / n for k, v in lean.timing.items()}
    torch.set_num_threads(1)
    return {"loop": "lean", "settings": _settings(args), "numba_tanh": fast_tanh, "n_envs": env.num_envs,
            "trial_agent_steps": trial_steps,
            "trials": [{"agent_steps_per_s": r, "agent_steps_per_cpu_s": c} for r, c in zip(rates, cpu_rates)],
            **_trial_stats(rates), "us_per_agent_step": parts, "us_per_agent_step_total": sum(parts.values()),
            "update_us_per_sample_epoch": parts["update"] / args.n_epochs,
            "gradient_steps_per_rollout": args.n_epochs * math.ceil(per_rollout / args.batch_size),
            "load_after": load()}


# ----------------------------------------------------------------------------- learning
def learning(configs: dict[str, tuple[TrainArgs, str]], seeds: int, steps: int) -> dict:
    import torch

    from agents.evaluation import EvalSpec
    from agents.lean_ppo import LeanPPO
    from agents.shared_vec_env import SharedPolicyVecEnv
    from agents.train import make_env, make_model

    torch.set_num_threads(1)
    out = {}
    for name, (base, loop) in configs.items():
        rows = []
        for seed in range(seeds):
            args = replace(base, seed=seed, timesteps=steps)
            t0 = time.perf_counter()
            if loop == "sb3":
                env = make_env(args)
                model = make_model(args, env)
                model.learn(steps)
            else:
                env = SharedPolicyVecEnv(args.n_grids, scenario=args.scenario, preset=args.preset_name,
                                         reward_weights={"r": args.r_weight})
                env.seed(seed)
                model = make_model(args, env)
                LeanPPO(model, env, seed=seed).learn(steps)
            wall = time.perf_counter() - t0
            test = EvalSpec("random_test", 32, reward_weights={"r": args.r_weight})(model.policy)
            step = EvalSpec("load_step", 1, reward_weights={"r": args.r_weight})(model.policy)
            rows.append({"seed": seed, "agent_steps": int(model.num_timesteps), "wall_s": wall,
                         "random_test_return": float(test["returns"].mean()), "random_test_failed": int(test["failed"].sum()),
                         "load_step_return": float(step["returns"].mean())})
            log(f"  learning {name} seed {seed}: random_test {rows[-1]['random_test_return']:.4g}, load_step "
                f"{rows[-1]['load_step_return']:.4g} ({wall:.0f} s, load {load()[0]})")
        out[name] = {"loop": loop, "settings": _settings(base), "agent_steps": steps, "runs": rows,
                     "random_test_return": ci95([r["random_test_return"] for r in rows]),
                     "load_step_return": ci95([r["load_step_return"] for r in rows]),
                     "wall_s": ci95([r["wall_s"] for r in rows]), "load_after": load()}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short trials and one learning seed: a smoke test")
    parser.add_argument("--trials", type=int, default=5, help="trials of SB3's loop and of the headline (default 5)")
    parser.add_argument("--trial-steps", type=int, default=1_003_520,
                        help="agent-steps per trial (default 1,003,520: 49 rollouts of 20,480)")
    parser.add_argument("--knob-trials", type=int, default=3, help="trials of every other configuration (default 3)")
    parser.add_argument("--knob-steps", type=int, default=409_600, help="agent-steps per such trial (default 409,600)")
    parser.add_argument("--learn-seeds", type=int, default=5, help="seeds of the learning comparison (0: none)")
    parser.add_argument("--learn-steps", type=int, default=1_003_520, help="agent-steps of each learning run")
    parser.add_argument("--out", help="also write the JSON to this file")
    parser.add_argument("--docs-from", help="run nothing: rewrite the docs blocks from this results file")
    ns = parser.parse_args(argv)
    if ns.docs_from:
        from benchmarks import update_docs

        return update_docs.main(["--only", "sb3-training,rllib-throughput"])
    for name in ("trials", "trial_steps", "knob_trials", "knob_steps", "learn_steps"):
        if getattr(ns, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(ns, name)}: expected at least 1")
    if ns.quick:
        ns.trials, ns.trial_steps, ns.knob_trials, ns.knob_steps = 2, 40_960, 1, 20_480
        ns.learn_seeds, ns.learn_steps = min(ns.learn_seeds, 2), 40_960
    import torch

    torch.set_num_threads(1)
    result = {"quick": ns.quick, "load_average_1_5_15": load(), "torch": torch.__version__, "nproc": os.cpu_count(),
              "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "arguments": {k: v for k, v in vars(ns).items() if k not in ("out", "docs_from")}}
    base = TrainArgs()
    log(f"start (load {load()})")
    result["micro"] = micro(ns.quick) | {"load_after": load()}
    log(f"micro: tanh {result['micro']['torch_tanh_ns_per_element']:.2f} -> "
        f"{result['micro']['numba_tanh_ns_per_element']:.2f} ns per element")
    result["env_only"] = env_only(base.n_grids, 40 if ns.quick else 400)
    log(f"env only: {result['env_only']['agent_steps_per_s']:,.0f} agent-steps/s")
    result["shipped_shared"] = bench_sb3(replace(base, trainer="sb3"), ns.trials, ns.trial_steps)
    log(f"SB3: {result['shipped_shared']['trial_median_agent_steps_per_s']:,.0f} agent-steps/s")
    result["headline"] = HEADLINE
    result["lean"] = {}
    for name, (args, fast, change) in lean_configs(base).items():
        full = name in (HEADLINE, "default")
        row = bench_lean(args, fast, ns.trials if full else ns.knob_trials, ns.trial_steps if full else ns.knob_steps)
        result["lean"][name] = {"change": change, **row}
        log(f"lean {name}: {row['trial_median_agent_steps_per_s']:,.0f} agent-steps/s (load {load()[0]})")
    head_args = lean_configs(base)[HEADLINE][0]
    result["update_profile"] = [{"settings": _settings(a), **update_profile(a), "load_after": load()}
                                for a in (base, head_args)]
    for prof in result["update_profile"]:
        log(f"update profile {prof['settings']}: {prof['profiled_us_per_sample_epoch']:.2f} µs per sample-epoch in "
            f"torch ops, {prof['wall_us_per_sample_epoch_under_profiler']:.2f} on the wall clock")
    if ns.learn_seeds:
        configs = lean_configs(base)
        result["learning"] = learning({"sb3": (replace(base, trainer="sb3"), "sb3"), "default": (base, "lean"),
                                       "net32": (configs["net32"][0], "lean"), HEADLINE: (head_args, "lean")},
                                      ns.learn_seeds, ns.learn_steps)
    result["load_average_end"] = load()
    result["target_agent_steps_per_s"] = TARGET_AGENT_STEPS_PER_S
    result["headline_met"] = result["lean"][HEADLINE]["trial_median_agent_steps_per_s"] >= TARGET_AGENT_STEPS_PER_S
    text = json.dumps(result, indent=1)
    print(text)
    if ns.out:
        Path(ns.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
