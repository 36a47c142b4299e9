#!/usr/bin/env python
"""The RL agents against Koopman-DMPC and droop on the test split, several seeds, mean and 95 % CI.

Run from the repository root (needs the ``rl`` extra)::

    PYTHONPATH=. python benchmarks/agents_results.py                 # 20 seeds, both presets
    PYTHONPATH=. python benchmarks/agents_results.py --seeds 3 --no-docs

Every policy runs the same episodes: scenario ``random_test`` (the test split of the training
distribution, never trained on) reset with seeds 0..n-1, on the ``paper`` and ``stressed``
presets, through :func:`mg_envs.policy.rollout` and scored by
:func:`mg_envs.evaluation.metrics.compute_metrics` (the env's default reward weights for the cost). The
shipped checkpoints of each preset are evaluated: ``ppo_shared_<preset>.zip`` (shared PPO) and
``ppo_central_<preset>.zip`` (shared actor trained with a centralised critic). Writes
``benchmarks/results_agents.json`` (with what each policy is held to: Koopman-DMPC its box,
horizon and weights, the checkpoints their training reward) and, unless ``--no-docs``, the
blocks of docs/agents.md through ``benchmarks/update_docs.py``: ``rl-results`` (this file) and
``sb3-training`` (the training throughput of ``benchmarks/results_training.json``, written by
``bench_training.py --out``, whose :func:`~benchmarks.training_docs.markdown` renders it;
docs/scale-out.md shows the same block).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

SCENARIO = "random_test"
PRESETS = ("paper", "stressed")
#: (column key, heading, how to get it from a trajectory and its metrics)
METRICS = (
    ("final_dev_pct", "final max \\|V − V_ref\\| (%)", lambda traj, m: float(np.max(np.abs(traj.v[-1] / traj.v_ref_v - 1)) * 100)),
    ("v_max_dev_pct", "max \\|V − V_ref\\| over the episode (%)", lambda traj, m: m["v_max_dev_pct"]),
    ("v_rms_dev_pct", "RMS deviation (%)", lambda traj, m: m["v_rms_dev_pct"]),
    ("episode_cost", "episode cost (env default weights)", lambda traj, m: m["episode_cost"]),
    ("time_outside_band_s", "time outside 0.95–1.05 V_ref (s)", lambda traj, m: m["time_outside_band_s"]),
)


def log(msg: str) -> None:
    print(f"[agents_results {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def mean_ci95(values) -> tuple[float, float]:
    """Mean and the half-width of its 95 % confidence interval (Student's t, n - 1 dof)."""
    from scipy.stats import t

    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return float(x.mean()), math.nan
    return float(x.mean()), float(t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))


def policies(preset: str) -> dict:
    """Name -> a function making the policy for ``preset``."""
    from agents import load_policy
    from baselines.droop import droop_policy
    from baselines.koopman_dmpc import koopman_dmpc_policy

    ckpt = ROOT / "agents" / "checkpoints"
    return {
        "droop": droop_policy,
        "koopman-dmpc": lambda: koopman_dmpc_policy(preset=preset),
        f"ppo-shared-{preset}": lambda: load_policy(ckpt / f"ppo_shared_{preset}.zip"),
        f"ppo-central-{preset}": lambda: load_policy(ckpt / f"ppo_central_{preset}.zip"),
    }


def held_to(name: str, preset: str, v_ref_v: float) -> dict:
    """What policy ``name`` of :func:`policies` is held to (box, horizon, weights), as bench_controllers records it."""
    from benchmarks.bench_controllers import DEFAULT_HORIZON, held_to_mpc, held_to_ppo

    if name == "koopman-dmpc":  # random_test has no controller block: Koopman-DMPC's defaults
        return held_to_mpc(DEFAULT_HORIZON, {}, v_ref_v)
    if name.startswith("ppo-"):
        return held_to_ppo(name.replace("-", "_"))
    return {"box_v": None, "horizon": None, "weights": None, "input_v": 0.0}


def evaluate(n_seeds: int) -> dict:
    from mg_envs.policy import rollout

    out: dict = {"scenario": SCENARIO, "seeds": list(range(n_seeds)), "presets": {}}
    for preset in PRESETS:
        rows = {}
        for name, make in policies(preset).items():
            per_seed = {key: [] for key, _, _ in METRICS}
            failed = 0
            for seed in range(n_seeds):
                traj = rollout(make(), scenario=SCENARIO, preset=preset, seed=seed)
                m = traj.metrics()
                failed += bool(m["failed"])
                for key, _, get in METRICS:
                    per_seed[key].append(get(traj, m))
            rows[name] = {"failed": failed, "per_seed": per_seed,
                          "held_to": held_to(name, preset, float(np.mean(traj.v_ref_v))),
                          **{key: dict(zip(("mean", "ci95"), mean_ci95(v))) for key, v in per_seed.items()}}
            log(f"{preset} {name}: final {rows[name]['final_dev_pct']['mean']:.3f} %")
        out["presets"][preset] = rows
    return out


def markdown(result: dict) -> list[str]:
    """The ``rl-results`` block of docs/agents.md from a results dict of :func:`evaluate`."""
    from benchmarks.docs_text import held_to_text

    n = len(result["seeds"])
    lines = [f"Scenario `{result['scenario']}`, seeds 0–{n - 1} (the same {n} episodes for every policy); "
             f"mean ± half-width of the 95 % confidence interval (Student's t over the {n} seeds). *Held to*: what "
             "each policy optimises or obeys; the episode cost is the same common cost for all (the env's default "
             "weights), and only Koopman-DMPC is held to a voltage box, 0.95–1.05 V_ref, the band the last column "
             "counts.", ""]
    head = "| preset | policy | held to | " + " | ".join(h for _, h, _ in METRICS) + " | failed |"
    lines += [head, "|" + "---|" * (len(METRICS) + 4)]
    for preset, rows in result["presets"].items():
        for name, row in rows.items():
            cells = [f"{row[key]['mean']:.3g} ± {row[key]['ci95']:.2g}" for key, _, _ in METRICS]
            lines.append(f"| {preset} | {name} | {held_to_text(row['held_to'])} | " + " | ".join(cells)
                         + f" | {row['failed']}/{n} |")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="episodes per policy and preset (default: 20)")
    parser.add_argument("--no-docs", action="store_true", help="do not rewrite docs/agents.md")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results_agents.json"), help="JSON output file")
    ns = parser.parse_args(argv)
    if ns.seeds < 1:
        parser.error(f"--seeds {ns.seeds}: expected at least 1")
    result = evaluate(ns.seeds)
    Path(ns.out).write_text(json.dumps(result, indent=1) + "\n")
    print("\n".join(markdown(result)))
    if not ns.no_docs:
        from benchmarks import update_docs

        update_docs.main(["--only", "rl-results,sb3-training"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
