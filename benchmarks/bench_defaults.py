#!/usr/bin/env python
"""Library-default PPO against the zero action: ``mg_envs/MicrogridRL-v0`` and ``mg_envs/Microgrid-v0``.

Run from the repository root::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_defaults.py --out benchmarks/results_defaults.json
    PYTHONPATH=. python benchmarks/bench_defaults.py --quick --out /tmp/results_defaults.json   # a smoke test

Each run is what a stable-baselines3 user writes first: ``make_vec_env(ENV_ID, seed=seed,
env_kwargs={"scenario": ...})`` (one env), ``PPO("MlpPolicy", env, seed=seed)`` with every PPO
default (2048 steps per rollout, minibatches of 64, 10 epochs, lr 3e-4, gamma 0.99, initial
sigma 1, gradient clipping 0.5) and ``learn(--timesteps)``, torch on one thread. Two cases:
``load_step`` (trained on ``load_step`` itself) and ``random_test`` (trained on the training
split ``random_train``, evaluated on the test split). The deterministic policy (the Gaussian's
mean) is then run through :func:`mg_envs.policy.rollout` on the evaluation episodes
(``load_step``: one, the scenario is fixed; ``random_test``: seeds 0 to ``--episodes`` - 1), and
so is the zero action (u = 0 for every inverter, the droop alone), and both are scored with the
common metrics of :mod:`mg_envs.evaluation.metrics` at the env's default weights, whatever
reward the run trained on. Per case and env id: the mean over ``--seeds`` training seeds with
the half-width of its 95 % confidence interval (Student's t), PPO's cost minus the zero
action's on the same episodes (paired, per seed), how many seeds beat the zero action, and the
training's own diagnostics at its end (the policy's sigma, the value loss and the explained
variance SB3 logs), which show why the default env does not learn.
``--default-seeds`` runs of ``mg_envs/Microgrid-v0`` go beside the ``--seeds`` of the RL id.

It writes ``results_defaults.json`` and (through ``update_docs.py``) the ``defaults-learn``
block of docs/agents.md and the ``defaults-learn-summary`` block of README.md. Benchmarks print numbers; they never assert.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

IDS = {"rl": "mg_envs/MicrogridRL-v0", "default": "mg_envs/Microgrid-v0"}
#: evaluation scenario -> training scenario
TRAIN_ON = {"load_step": "load_step", "random_test": "random_train"}
METRICS = ("episode_cost", "v_rms_dev_pct", "v_max_dev_pct")


def log(msg: str) -> None:
    print(f"[bench_defaults {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def ci95(values) -> dict:
    from scipy import stats

    v = np.asarray(values, dtype=float)
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan
    return {"mean": float(v.mean()), "ci95": half, "n": int(len(v))}


def eval_seeds(scenario: str, episodes: int) -> list[int]:
    return [0] if scenario == "load_step" else list(range(episodes))


def env_kwargs(arm: str, scenario: str) -> dict:
    """The PettingZoo keywords of the env a run of ``arm`` trained on, for ``scenario``."""
    from mg_envs.envs.rl_preset import rl_kwargs

    return rl_kwargs(scenario=scenario) if arm == "rl" else {"scenario": scenario}


class JointPolicy:
    """An SB3 model of the Gymnasium face (joint observation in agent order) as an mg_envs policy."""

    name = "ppo"

    def __init__(self, model):
        self.model = model

    def reset(self, context) -> None:
        self.agents = tuple(context.agents)

    def act(self, observations):
        action, _ = self.model.predict(np.concatenate([observations[a] for a in self.agents]), deterministic=True)
        return {a: action[i:i + 1] for i, a in enumerate(self.agents)}


class ZeroAction:
    name = "zero"

    def reset(self, context) -> None:
        self.agents = tuple(context.agents)

    def act(self, observations):
        return {a: np.zeros(1, np.float32) for a in self.agents}


def score(policy, kwargs: dict, seeds: list[int]) -> dict:
    """Mean of each common metric over the episodes (default weights), and the failed episodes."""
    from mg_envs.policy import rollout
    from mg_envs.sim.reward import RewardWeights

    ms = [rollout(policy, seed=s, **kwargs).metrics(weights=RewardWeights()) for s in seeds]
    out = {k: float(np.mean([m[k] for m in ms])) for k in METRICS}
    out["failed"] = int(sum(bool(m["failed"]) for m in ms))
    return out


def train_and_score(arm: str, scenario: str, seed: int, timesteps: int, episodes: int) -> dict:
    """One run: default PPO on ``IDS[arm]`` for ``timesteps`` steps, then its scores."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    import mg_envs  # noqa: F401 - registers the ids

    torch.set_num_threads(1)
    venv = make_vec_env(IDS[arm], n_envs=1, seed=seed, env_kwargs={"scenario": TRAIN_ON[scenario]})
    model = PPO("MlpPolicy", venv, seed=seed, device="cpu")
    diagnostics = []

    class Diagnostics(BaseCallback):
        """After each rollout: the policy's sigma and the last update's value loss and explained variance."""

        def _on_rollout_end(self) -> None:
            logged = self.model.logger.name_to_value
            diagnostics.append({"timesteps": int(self.num_timesteps),
                                "sigma": float(torch.exp(self.model.policy.log_std.detach()).mean()),
                                "value_loss": _finite(logged.get("train/value_loss")),
                                "explained_variance": _finite(logged.get("train/explained_variance"))})

        def _on_step(self) -> bool:
            return True

    t0 = time.perf_counter()
    model.learn(timesteps, callback=Diagnostics())
    wall = time.perf_counter() - t0
    scores = score(JointPolicy(model), env_kwargs(arm, scenario), eval_seeds(scenario, episodes))
    return {"arm": arm, "scenario": scenario, "seed": seed, "train_wall_s": wall, "timesteps": int(model.num_timesteps),
            "sigma_end": float(torch.exp(model.policy.log_std.detach()).mean()), "diagnostics": diagnostics,
            "load_after": load(), **scores}


def exploration(arm: str, episodes: int = 5) -> dict:
    """Mean reward per step (the env's own reward) of the zero action and of PPO's first actions.

    PPO starts from a zero-mean Gaussian of sigma 1 clipped to [-1, 1]: drawn here from a seeded
    generator on ``load_step``, over ``episodes`` episodes.
    """
    import gymnasium as gym

    import mg_envs  # noqa: F401 - registers the ids

    env = gym.make(IDS[arm], scenario="load_step")
    out = {}
    for name in ("zero", "gaussian"):
        rng = np.random.default_rng(0)
        rewards = []
        for ep in range(episodes):
            env.reset(seed=ep)
            done = False
            while not done:
                a = np.zeros(5, np.float32) if name == "zero" else np.clip(rng.normal(size=5), -1, 1).astype(np.float32)
                _, r, term, trunc, _ = env.step(a)
                rewards.append(r)
                done = term or trunc
        out[f"{name}_reward_per_step"] = float(np.mean(rewards))
        out[f"{name}_return"] = float(np.sum(rewards) / episodes)
    return out


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def summarise(runs: list[dict], zero: dict) -> dict:
    out = {}
    for arm in IDS:
        for scenario in TRAIN_ON:
            rows = [r for r in runs if r["arm"] == arm and r["scenario"] == scenario]
            if not rows:
                continue
            z = zero[scenario]
            last = [r["diagnostics"][-1] for r in rows if r["diagnostics"]]
            out[f"{arm}/{scenario}"] = {
                "arm": arm, "env_id": IDS[arm], "scenario": scenario, "trained_on": TRAIN_ON[scenario],
                **{k: ci95([r[k] for r in rows]) for k in METRICS},
                "cost_minus_zero": ci95([r["episode_cost"] - z["episode_cost"] for r in rows]),
                "seeds_better_than_zero": int(sum(r["episode_cost"] < z["episode_cost"] for r in rows)),
                "failed_episodes": int(sum(r["failed"] for r in rows)),
                "sigma_end": ci95([r["sigma_end"] for r in rows]),
                "explained_variance_end": ci95([d["explained_variance"] for d in last if d["explained_variance"] is not None]),
                "value_loss_end": ci95([d["value_loss"] for d in last if d["value_loss"] is not None]),
                "train_wall_s": ci95([r["train_wall_s"] for r in rows]),
            }
    return out


def _pm(x: dict, fmt: str = ".3g") -> str:
    if not x or x.get("n", 0) == 0:
        return "-"
    return f"{x['mean']:{fmt}}" + ("" if math.isnan(x["ci95"]) else f" ± {x['ci95']:.2g}")


def _source(r: dict) -> str:
    return (f"from `benchmarks/results_defaults.json` (`benchmarks/bench_defaults.py`, {r['generated']}; "
            f"{r['nproc']} cores, {r['jobs']} run(s) at a time, torch on 1 thread, load average "
            f"{r['load_average_start'][0]:g} at the start and {r['load_average_end'][0]:g} at the end; "
            f"{r['wall_s'] / 60:.0f} min in all)")


def markdown(r: dict) -> list[str]:
    """The ``defaults-learn`` block of docs/agents.md."""
    a = r["settings"]
    n = {arm: len({x["seed"] for x in r["runs"] if x["arm"] == arm}) for arm in IDS}
    lines = [f"SB3 PPO with every default through `make_vec_env` (one env, {a['timesteps']:,} steps per run), "
             f"{n['rl']} seeds on `mg_envs/MicrogridRL-v0` and {n['default']} on `mg_envs/Microgrid-v0`, "
             "each case trained on its training scenario and scored deterministically with the common metrics "
             f"(the env's default weights) on `load_step` (its one episode) and on {a['episodes']} episodes of "
             f"`random_test` (seeds 0–{a['episodes'] - 1}); mean ± half-width of the 95 % confidence interval "
             f"over the seeds, {_source(r)}.", ""]
    if r.get("quick"):
        lines += ["> **Quick run**: tiny budgets, a check that the benchmark runs, not a measurement.", ""]
    if not r.get("complete", True):
        asked = len(TRAIN_ON) * (a["seeds"] + a["default_seeds"])
        lines += [f"> **Stopped part-way**: {len(r['runs'])} of the {asked} runs asked for; each row counts the "
                  "seeds it has.", ""]
    lines += ["| env id | scenario (trained on) | episode cost (V²): PPO | zero action | PPO − zero | "
              "seeds below zero's cost | RMS \\|V − V_ref\\| (%): PPO | zero action | σ at the end | "
              "explained variance at the end | training wall (s) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in r["summary"].values():
        z = r["zero_action"][row["scenario"]]
        lines.append(
            f"| `{row['env_id']}` | `{row['scenario']}` (`{row['trained_on']}`) | {_pm(row['episode_cost'])} | "
            f"{z['episode_cost']:.3g} | {_pm(row['cost_minus_zero'])} | "
            f"{row['seeds_better_than_zero']}/{row['episode_cost']['n']} | {_pm(row['v_rms_dev_pct'])} | "
            f"{z['v_rms_dev_pct']:.3g} | {_pm(row['sigma_end'])} | {_pm(row['explained_variance_end'], '.2f')} | "
            f"{_pm(row['train_wall_s'], '.0f')} |")
    ex = r["exploration"]
    lines += ["", "Reward per step on `load_step` (each env's own reward), the zero action against PPO's first "
              "actions (a Gaussian of σ = 1 around 0, clipped to [−1, 1]): " + "; ".join(
                  f"`{IDS[arm]}` {ex[arm]['zero_reward_per_step']:.3g} against {ex[arm]['gaussian_reward_per_step']:.3g} "
                  f"(an episode's return {ex[arm]['gaussian_return']:.3g})" for arm in IDS) + "."]
    losses = []
    for arm in IDS:
        first = [x["diagnostics"][1]["value_loss"] for x in r["runs"] if x["arm"] == arm and len(x["diagnostics"]) > 1
                 and x["diagnostics"][1]["value_loss"] is not None]
        last = [row["value_loss_end"] for row in r["summary"].values() if row["arm"] == arm]
        if first and last:
            losses.append(f"`{IDS[arm]}` {_pm(ci95(first), '.2g')} after the first update, "
                          + " and ".join(_pm(x, ".2g") for x in last) + " at the end (the two cases)")
    if losses:
        lines += ["", "PPO's value loss, mean over the runs: " + "; ".join(losses) + "."]
    return lines


def readme_markdown(r: dict) -> list[str]:
    """The ``defaults-learn`` block of README.md: one line per case of the RL id."""
    a = r["settings"]
    lines = []
    for row in r["summary"].values():
        if row["arm"] != "rl":
            continue
        z = r["zero_action"][row["scenario"]]
        lines.append(f"- `{row['scenario']}`: episode cost {_pm(row['episode_cost'])} V² against the zero "
                     f"action's {z['episode_cost']:.3g} ({row['seeds_better_than_zero']}/{row['episode_cost']['n']} "
                     "seeds below it)")
    seeds = len({x["seed"] for x in r["runs"] if x["arm"] == "rl"})
    return [f"Default PPO on `mg_envs/MicrogridRL-v0`, {a['timesteps']:,} steps, {seeds} seeds, scored with the "
            "common metrics (mean ± 95 % CI over the seeds), " + _source(r) + ":", "", *lines]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one seed, 4096 steps, 2 episodes: a smoke test")
    parser.add_argument("--seeds", type=int, default=5, help="training seeds of mg_envs/MicrogridRL-v0 (default 5)")
    parser.add_argument("--default-seeds", type=int, default=2,
                        help="training seeds of mg_envs/Microgrid-v0, for the comparison (default 2; 0: none)")
    parser.add_argument("--timesteps", type=int, default=100_000, help="env steps per run (default 100,000)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes of random_test (default 20)")
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time, one process each (default 1)")
    parser.add_argument("--out", help="also write the JSON to this file")
    ns = parser.parse_args(argv)
    if ns.quick:
        ns.seeds, ns.default_seeds, ns.timesteps, ns.episodes = 1, min(ns.default_seeds, 1), 4096, 2
    for name in ("seeds", "timesteps", "episodes", "jobs"):
        if getattr(ns, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(ns, name)}: expected at least 1")
    if ns.default_seeds < 0:
        parser.error(f"--default-seeds {ns.default_seeds}: expected at least 0")
    import stable_baselines3
    import torch

    t0 = time.perf_counter()
    result = {"quick": ns.quick, "load_average_start": load(), "nproc": os.cpu_count(), "jobs": ns.jobs,
              "torch": torch.__version__, "stable_baselines3": stable_baselines3.__version__,
              "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "settings": {"timesteps": ns.timesteps, "seeds": ns.seeds, "default_seeds": ns.default_seeds,
                           "episodes": ns.episodes, "train_on": TRAIN_ON}}
    from mg_envs.envs.rl_preset import RL_DEFAULTS

    result["rl_defaults"] = RL_DEFAULTS
    result["exploration"] = {arm: exploration(arm) for arm in IDS}
    log(f"exploration: {result['exploration']}")
    result["zero_action"] = {sc: score(ZeroAction(), {"scenario": sc}, eval_seeds(sc, ns.episodes)) for sc in TRAIN_ON}
    log(f"zero action: {result['zero_action']} (load {load()[0]})")
    # the default id's first seed early, so that a run stopped part-way still compares the two ids
    tasks = [("default", sc, 0) for sc in TRAIN_ON if ns.default_seeds] + [
        ("rl", sc, seed) for seed in range(ns.seeds) for sc in TRAIN_ON] + [
        ("default", sc, seed) for seed in range(1, ns.default_seeds) for sc in TRAIN_ON]
    runs = []
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        futures = [pool.submit(train_and_score, arm, sc, seed, ns.timesteps, ns.episodes) for arm, sc, seed in tasks]
        for fut in futures:
            row = fut.result()
            runs.append(row)
            log(f"{row['arm']} {row['scenario']} seed {row['seed']}: cost {row['episode_cost']:.4g} "
                f"(zero {result['zero_action'][row['scenario']]['episode_cost']:.4g}), sigma {row['sigma_end']:.3g}, "
                f"{row['train_wall_s']:.0f} s, load {row['load_after'][0]}")
            # the results so far after every run: a run stopped part-way leaves its finished seeds
            text = finish(result, runs, t0, complete=len(runs) == len(tasks))
            if ns.out:
                Path(ns.out).write_text(text + "\n")
    print(text)
    if ns.out:
        log(f"wrote {ns.out}")
    return 0


def finish(result: dict, runs: list[dict], t0: float, complete: bool) -> str:
    result["complete"] = complete
    result["runs"] = runs
    result["summary"] = summarise(runs, result["zero_action"])
    result["load_average_end"] = load()
    result["wall_s"] = time.perf_counter() - t0
    return json.dumps(result, indent=1)


if __name__ == "__main__":
    sys.exit(main())
