#!/usr/bin/env python
"""Agent-steps per second of PPO training on the parameter-sharing VecEnv (collection + update).

Run from the repository root::

    PYTHONPATH=. python benchmarks/bench_training.py            # 6 timed rollouts per configuration
    PYTHONPATH=. python benchmarks/bench_training.py --quick    # 2 timed rollouts, 32 grids instead of 64

One JSON object goes to stdout, progress to stderr. Configurations (same env, reward and policy
settings as ``python -m agents.train``: training split, ``reward_weights={"r": 0.2}``,
``log_std_init=-1.5``, MLP 64-64, gamma 0.98):

* ``shipped_shared`` / ``shipped_central``: the defaults of :class:`agents.train.TrainArgs`
  (64 grids x 5 inverters, ``n_steps`` 64, minibatch 2048, 10 epochs), plain and centralised critic;
* ``previous_shared``: the settings the checkpoints were first trained with (16 grids,
  ``n_steps`` 128, minibatch 256, 10 epochs) on the same VecEnv, for comparison;
* ``env_only``: the VecEnv stepped with zero actions (no policy), the ceiling of collection.

For each: ``agent_steps_per_s`` on the wall clock and ``agent_steps_per_cpu_s`` on this process's
CPU time over all timed rollouts (on a machine shared with other jobs the CPU figure is the
steadier one), with the collection's and the update's share of the wall time. Each timed rollout
(its collection and the update after it) is also a trial of its own: ``trials`` holds the
agent-steps per second of every one (wall and CPU), ``trial_median_agent_steps_per_s`` and
``trial_range_agent_steps_per_s`` their median and spread; the docs quote the median with the
range. One warm-up rollout (numba compilation, torch set-up) precedes the timed ones. Benchmarks
print numbers; they never assert.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from agents.train import TrainArgs, make_env, make_model  # noqa: E402

#: the issue's target, agent-steps/s of PPO training with the shipped settings
TARGET_AGENT_STEPS_PER_S = 20_000.0


def log(msg: str) -> None:
    print(f"[bench_training {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def bench_ppo(args: TrainArgs, rollouts: int) -> dict:
    """Time ``rollouts`` PPO iterations (collection + update) after a warm-up iteration."""
    from stable_baselines3.common.callbacks import BaseCallback

    env = make_env(args)
    model = make_model(args, env)
    per_rollout = args.n_steps * env.num_envs
    marks: list[tuple[str, float, float]] = []

    class Marks(BaseCallback):
        def _on_rollout_start(self) -> None:
            marks.append(("start", time.perf_counter(), time.process_time()))

        def _on_rollout_end(self) -> None:
            marks.append(("end", time.perf_counter(), time.process_time()))

        def _on_step(self) -> bool:
            return True

    model.learn(total_timesteps=per_rollout)  # warm-up
    marks.clear()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=rollouts * per_rollout, reset_num_timesteps=False, callback=Marks())
    wall1, cpu1 = time.perf_counter(), time.process_time()
    wall, cpu = wall1 - wall0, cpu1 - cpu0
    steps = rollouts * per_rollout
    starts = [m for m in marks if m[0] == "start"]
    collect = sum(b[1] - a[1] for a, b in zip(marks[::2], marks[1::2]))
    # trial k: rollout k's collection and the update after it, up to the next rollout (or the end)
    bounds = [(a[1], a[2]) for a in starts] + [(wall1, cpu1)]
    trials = [{"agent_steps_per_s": round(per_rollout / (b[0] - a[0]), 1),
               "agent_steps_per_cpu_s": round(per_rollout / (b[1] - a[1]), 1)} for a, b in zip(bounds, bounds[1:])]
    rates = [t["agent_steps_per_s"] for t in trials]
    return {
        "n_envs": env.num_envs, "n_grids": args.n_grids, "n_steps": args.n_steps, "batch_size": args.batch_size,
        "n_epochs": args.n_epochs, "critic": args.critic, "agent_steps": steps, "wall_s": round(wall, 3),
        "agent_steps_per_s": round(steps / wall, 1), "agent_steps_per_cpu_s": round(steps / cpu, 1),
        "collection_share": round(collect / wall, 3), "update_share": round(1 - collect / wall, 3),
        "trials": trials, "trial_median_agent_steps_per_s": round(float(np.median(rates)), 1),
        "trial_range_agent_steps_per_s": [min(rates), max(rates)],
        "load_after": load(),
    }


def bench_env(args: TrainArgs, steps: int) -> dict:
    env = make_env(args)
    env.reset()
    zero = np.zeros((env.num_envs, 1), np.float32)
    for _ in range(10):
        env.step(zero)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        env.step(zero)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    n = steps * env.num_envs
    return {"n_envs": env.num_envs, "agent_steps": n, "agent_steps_per_s": round(n / wall, 1),
            "agent_steps_per_cpu_s": round(n / cpu, 1), "load_after": load()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 timed rollouts of 32 grids per configuration")
    parser.add_argument("--rollouts", type=int, default=6, help="timed rollouts (trials) per configuration (default: 6)")
    parser.add_argument("--out", help="also write the JSON to this file")
    ns = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    shipped = TrainArgs(preset="paper")
    if ns.quick:
        shipped = replace(shipped, n_grids=32)
    if ns.rollouts < 1:
        parser.error(f"--rollouts {ns.rollouts}: expected at least 1")
    rollouts = 2 if ns.quick else ns.rollouts
    configs = {
        "shipped_shared": shipped,
        "shipped_central": replace(shipped, critic="central"),
        "previous_shared": replace(shipped, n_grids=16, n_steps=128, batch_size=256, n_epochs=10),
    }
    result = {"quick": ns.quick, "rollouts": rollouts, "load_average_1_5_15": load(),
              "torch_threads": torch.get_num_threads(), "nproc": os.cpu_count(),
              "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    result["env_only"] = bench_env(shipped, 50 if ns.quick else 300)
    log(f"env only: {result['env_only']['agent_steps_per_s']:.0f} agent-steps/s")
    for key, args in configs.items():
        result[key] = bench_ppo(args, rollouts)
        log(f"{key}: {result[key]['agent_steps_per_s']:.0f} agent-steps/s (load {load()})")
    result["load_average_end"] = load()
    result["target_agent_steps_per_s"] = TARGET_AGENT_STEPS_PER_S
    result["met_wall"] = result["shipped_shared"]["agent_steps_per_s"] >= TARGET_AGENT_STEPS_PER_S
    result["met_cpu"] = result["shipped_shared"]["agent_steps_per_cpu_s"] >= TARGET_AGENT_STEPS_PER_S
    text = json.dumps(result, indent=1)
    print(text)
    if ns.out:
        Path(ns.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
