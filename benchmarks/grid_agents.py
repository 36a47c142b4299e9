#!/usr/bin/env python
"""PPO on every shipped benchmark grid and a 100-inverter synthetic grid, against Koopman-DMPC.

Run from the repository root (needs the ``rl`` extra)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/grid_agents.py --train   # train, then evaluate
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/grid_agents.py           # evaluate the shipped ones
    PYTHONPATH=. python benchmarks/grid_agents.py --docs-from benchmarks/results_grid_agents.json

``--train`` trains, for each grid of :data:`GRIDS`, PPO with a shared critic and PPO with a
centralised critic (``python -m agents.train --grid <grid> --critic shared|central``, the lean
loop, the training defaults; about :data:`ENVS_PER_STEP` inverters stepped together, so
``n_grids`` shrinks as the grid grows) on the grid's randomized training split (``random_train``
drawn on that grid), and writes them into ``agents/checkpoints`` as
``ppo_<critic>_<grid>.zip`` (with the numpy actor and the training summary beside it), the
files :mod:`agents.shipped` registers as ``ppo-shared-<grid>`` and ``ppo-central-<grid>``.

The evaluation runs every policy on the same episodes: ``random_test`` on the grid (seeds
0..n-1; the test split, never trained on), the grid's default preset, through the registered
policy factories of ``mg-eval`` (Koopman-DMPC with the grid's shipped Koopman models, or models
fitted from the grid's identification data where none are shipped), scored by the common
metrics (:func:`mg_envs.policy.rollout`'s trajectory metrics). Columns: episode cost (the env's
default weights), RMS voltage deviation, final max deviation, reactive-power sharing error
(relative), failed episodes; mean and the half-width of the 95 % confidence interval (Student's
t over the seeds). Writes ``benchmarks/results_grid_agents.json`` and, unless ``--no-docs``, the
``grid-agents`` block of docs/agents.md through ``benchmarks/update_docs.py``. Benchmarks print
numbers; they never assert.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks.agents_results import mean_ci95  # noqa: E402

#: The grids trained on: every shipped benchmark feeder and a 100-inverter synthetic feeder.
GRIDS = ("ieee33", "cigre_lv", "cigre_mv", "synthetic_feeder_100")
CRITICS = ("shared", "central")
SCENARIO = "random_test"
#: Inverters stepped together in training (the paper grid's default: 64 grids x 5 inverters).
ENVS_PER_STEP = 320
CHECKPOINTS = ROOT / "agents" / "checkpoints"
#: (key, heading, from a trajectory and its metrics)
METRICS = (
    ("episode_cost", "episode cost", lambda traj, m: m["episode_cost"]),
    ("v_rms_dev_pct", "RMS dev (%)", lambda traj, m: m["v_rms_dev_pct"]),
    ("final_dev_pct", "final max \\|V − V_ref\\| (%)",
     lambda traj, m: float(np.max(np.abs(traj.v[-1] / traj.v_ref_v - 1)) * 100)),
    ("q_sharing_err_rel", "Q sharing error (rel.)", lambda traj, m: m["q_sharing_err_rel"]),
)


def log(msg: str) -> None:
    print(f"[grid_agents {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def checkpoint_file(critic: str, grid: str) -> str:
    """``ppo_<critic>_<grid>.zip``: the file name :mod:`agents.shipped` registers."""
    return f"ppo_{critic}_{grid}.zip"


def policy_name(critic: str, grid: str) -> str:
    """The registered name, ``ppo-shared-cigre-mv``."""
    return f"ppo-{critic}-{grid.replace('_', '-')}"


def train(grids, timesteps: int, seed: int) -> dict:
    """Train both critics on every grid into agents/checkpoints; the training summaries."""
    from agents.train import TrainArgs, train as run
    from mg_envs.grid import load_grid

    summaries = {}
    for grid in grids:
        n = load_grid(grid).n_inverters
        n_grids = max(2, round(ENVS_PER_STEP / n))
        for critic in CRITICS:
            args = TrainArgs(grid=grid, critic=critic, timesteps=timesteps, n_grids=n_grids, seed=seed,
                             out=str(CHECKPOINTS / checkpoint_file(critic, grid)))
            log(f"training {policy_name(critic, grid)}: {n} inverters, {n_grids} grids, {timesteps:,} agent-steps")
            out = run(args, progress=False)
            summaries[policy_name(critic, grid)] = json.loads(out.with_suffix(".train.json").read_text())
            log(f"  {out.name}: {summaries[policy_name(critic, grid)]['agent_steps_per_s']:,.0f} agent-steps/s")
    return summaries


def evaluate(grids, n_seeds: int) -> dict:
    from mg_envs.evaluation.policies import RunSpec, resolve_policy
    from mg_envs.grid import load_grid
    from mg_envs.policy import rollout
    from mg_envs.scenarios import load_scenario

    out: dict = {"scenario": SCENARIO, "seeds": list(range(n_seeds)), "grids": {}}
    for grid in grids:
        g = load_grid(grid)
        preset = g.default_preset or "paper"
        scenario = load_scenario(SCENARIO, grid=g)
        names = ["droop", "koopman-dmpc"] + [policy_name(c, grid) for c in CRITICS]
        rows = {}
        shared: dict = {}
        for name in names:
            per_seed = {key: [] for key, _, _ in METRICS}
            failed = 0
            t0 = time.perf_counter()
            source = resolve_policy(name, shared=shared, log=log)
            for seed in range(n_seeds):
                spec = RunSpec(scenario, preset, seed, grid=grid)
                policy = source.make(spec)
                traj = rollout(policy, scenario=scenario, preset=preset, grid=grid, seed=seed)
                m = traj.metrics()
                failed += bool(m["failed"])
                for key, _, get in METRICS:
                    per_seed[key].append(get(traj, m))
            rows[name] = {"failed": failed, "per_seed": per_seed, "wall_s": round(time.perf_counter() - t0, 2),
                          **{key: dict(zip(("mean", "ci95"), mean_ci95(v))) for key, v in per_seed.items()}}
            log(f"{grid} {name}: cost {rows[name]['episode_cost']['mean']:.4g}, RMS "
                f"{rows[name]['v_rms_dev_pct']['mean']:.3f} %, {failed} failed")
        out["grids"][grid] = {"preset": preset, "n_inverters": g.n_inverters, "policies": rows}
    return out


def markdown(result: dict) -> list[str]:
    """The ``grid-agents`` block of docs/agents.md."""
    n = len(result["seeds"])
    lines = [f"Scenario `{result['scenario']}` drawn on each grid, seeds 0–{n - 1} (the same {n} episodes for "
             f"every policy), each grid's default preset; mean ± half-width of the 95 % confidence interval "
             f"(Student's t over the {n} seeds). The episode cost is the env's default common cost on that grid "
             "(V², so it grows with the grid's voltage level: compare within a grid). PPO was trained on the "
             "grid's `random_train` split (`benchmarks/grid_agents.py --train`); Koopman-DMPC is the registered "
             "`koopman-dmpc` with the grid's Koopman models.", ""]
    lines += ["| grid | inverters | policy | " + " | ".join(h for _, h, _ in METRICS) + " | failed |",
              "|" + "---|" * (len(METRICS) + 4)]
    for grid, entry in result["grids"].items():
        for name, row in entry["policies"].items():
            cells = [f"{row[key]['mean']:.3g} ± {row[key]['ci95']:.2g}" for key, _, _ in METRICS]
            lines.append(f"| {grid} | {entry['n_inverters']} | {name} | " + " | ".join(cells)
                         + f" | {row['failed']}/{n} |")
    best = []
    for grid, entry in result["grids"].items():
        rows = entry["policies"]
        ppo = min((r for r in rows if r.startswith("ppo-")), key=lambda r: rows[r]["episode_cost"]["mean"], default=None)
        if ppo is None or "koopman-dmpc" not in rows:
            continue
        ratio = rows[ppo]["episode_cost"]["mean"] / rows["koopman-dmpc"]["episode_cost"]["mean"]
        best.append(f"{grid}: {ppo} {ratio:.2f}x Koopman-DMPC's cost")
    if best:
        lines += ["", "Best PPO against Koopman-DMPC (ratio of mean episode costs): " + "; ".join(best) + "."]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", action="store_true", help="train the checkpoints first (into agents/checkpoints)")
    parser.add_argument("--timesteps", type=int, default=1_000_000, help="agent-steps per training run")
    parser.add_argument("--train-seed", type=int, default=0, help="seed of the training runs")
    parser.add_argument("--seeds", type=int, default=20, help="evaluation episodes per policy and grid (default 20)")
    parser.add_argument("--grids", default=",".join(GRIDS), help="comma-separated grids (default: all)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results_grid_agents.json"), help="JSON output")
    parser.add_argument("--no-docs", action="store_true", help="do not rewrite docs/agents.md's block")
    parser.add_argument("--docs-from", help="run nothing: print the block of this results file")
    ns = parser.parse_args(argv)
    if ns.docs_from:
        print("\n".join(markdown(json.loads(Path(ns.docs_from).read_text()))))
        return 0
    grids = [g for g in ns.grids.split(",") if g]
    unknown = [g for g in grids if g not in GRIDS]
    if unknown:
        parser.error(f"--grids {','.join(unknown)}: expected some of {','.join(GRIDS)}")
    if ns.seeds < 2:
        parser.error(f"--seeds {ns.seeds}: expected at least 2 (a confidence interval needs two)")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    t0 = time.time()
    result: dict = {"machine": {"cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                                "load_before": [round(x, 2) for x in os.getloadavg()]},
                    "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    if ns.train:
        result["training"] = train(grids, ns.timesteps, ns.train_seed)
    result.update(evaluate(grids, ns.seeds))
    result["machine"]["load_after"] = [round(x, 2) for x in os.getloadavg()]
    result["wall_s"] = round(time.time() - t0, 1)
    Path(ns.out).write_text(json.dumps(result, indent=1) + "\n")
    print("\n".join(markdown(result)))
    if not ns.no_docs:
        from benchmarks import update_docs

        update_docs.main(["--only", "grid-agents"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
