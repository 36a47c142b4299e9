"""Training throughput of the RLlib path (0, 1, 2 env runners) and a learning check, as JSON.

    python benchmarks/bench_rllib.py --out benchmarks/results_rllib.json
    python benchmarks/bench_rllib.py --quick --out /tmp/results_rllib.json   # a short check that it runs
    python benchmarks/bench_rllib.py --table-from benchmarks/results_rllib.json

Run it with a Python that has the ``rllib`` extra (ray pins gymnasium 1.2.2, so that is usually
a venv of its own). Throughput is agent-steps per second of PPO training, sampling and updates
together: the agent-steps sampled after the first iteration divided by the wall time those later
iterations took (the first one is warm-up; building the algorithm and starting the runners come
before it). It uses the training settings that learn (R = 0.2, initial log-std -1.5) on the
randomized training split. A learning check then trains the shared policy on ``--learn-steps``
agent-steps with 2 env runners and evaluates it beside droop on load_step, line_switch and
comm_change (paper preset, seed 0) with ``mg_envs.policy.rollout``.

Everything the results file holds is written here: the versions, the machine's CPU count, the
load average at the start and at the end (``load_average_start``, ``load_average_end``) and the
time. The SB3 path's throughput is not measured here: ``bench_training.py`` measures it
(``benchmarks/results_training.json``), and :func:`table` puts its figure in the same table, so
the docs quote one SB3 figure from one file. ``benchmarks/update_docs.py`` writes the table into
docs/scale-out.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
def bench_rllib(runners: int, iterations: int, train_batch: int, workdir: Path, envs_per_runner: int = 1) -> dict:
    """One RLlib run of ``iterations`` PPO updates with ``runners`` remote env runners."""
    from agents.rllib_train import META_FILE, RLlibTrainArgs, train

    from mg_envs.microgrid_v0 import parallel_env

    n_inv = len(parallel_env().possible_agents)
    args = replace(RLlibTrainArgs(), num_env_runners=runners, train_batch=train_batch, envs_per_runner=envs_per_runner,
                   timesteps=iterations * train_batch * n_inv, out=str(workdir / f"runners{runners}"))
    t0 = time.perf_counter()
    out = train(args, log=lambda line: None)
    total = time.perf_counter() - t0
    history = json.loads((out / META_FILE).read_text())["history"]
    first, last = history[0], history[-1]
    later_steps = last["agent_steps"] - first["agent_steps"]
    later_wall = last["wall_s"] - first["wall_s"]
    return {"num_env_runners": runners, "envs_per_runner": envs_per_runner, "iterations": len(history), "train_batch_env_steps": train_batch,
            "agent_steps": last["agent_steps"], "build_and_train_wall_s": round(total, 3),
            "first_iteration_wall_s": first["wall_s"],
            "agent_steps_per_s": round(later_steps / later_wall, 1) if later_wall > 0 else None}


LEARN_SCENARIOS = ("load_step", "line_switch", "comm_change")
LEARN_METRICS = ("v_max_dev_pct", "episode_cost")


def learning_check(agent_steps: int, runners: int, workdir: Path) -> dict:
    """Train the shared policy on ``agent_steps`` and evaluate it beside droop (paper preset, seed 0)."""
    from agents.rllib_policy import load_policy
    from agents.rllib_train import META_FILE, RLlibTrainArgs, train
    from baselines.droop import droop_policy

    from mg_envs.policy import rollout

    args = replace(RLlibTrainArgs(), num_env_runners=runners, timesteps=agent_steps, out=str(workdir / "learn"))
    out = train(args, log=lambda line: None)
    history = json.loads((out / META_FILE).read_text())["history"]
    returns = [row["episode_return_mean"] for row in history if row["episode_return_mean"] is not None]
    policies = {"rllib": load_policy(out), "droop": droop_policy()}
    scenarios = {}
    for sc in LEARN_SCENARIOS:
        scenarios[sc] = {}
        for label, policy in policies.items():
            metrics = rollout(policy, scenario=sc, preset=args.preset, seed=0).metrics()
            scenarios[sc][label] = {k: float(metrics[k]) for k in LEARN_METRICS}
    return {"agent_steps": history[-1]["agent_steps"], "num_env_runners": runners, "preset": args.preset,
            "train_wall_s": history[-1]["wall_s"], "iterations": len(history),
            "first_episode_return_mean": returns[0] if returns else None,
            "last_episode_return_mean": returns[-1] if returns else None, "eval_seed": 0, "scenarios": scenarios,
            "held_to": held_to(args)}


def held_to(args) -> dict:
    """What the RLlib policy is held to: its training reward (no box), as bench_controllers records PPO's."""
    from mg_envs.sim.reward import RewardWeights

    w = RewardWeights.from_any({"r": args.r_weight})
    return {"box_v": None, "horizon": None, "weights": {"q": w.q, "r": w.r, "s": w.s, "input_term": w.input_term},
            "band_penalty_outside_frac": w.band_frac,
            "trained_on": {"scenario": args.scenario, "control_period_s": 0.1, "gamma": args.gamma}}


def _num(x) -> str:
    return "n/a (no episode ended)" if x is None else f"{x:,.0f}"


def table(result: dict, training: dict | None = None) -> str:
    """Markdown table of a result of this script: one row per RLlib run, then SB3 from ``training``.

    ``training`` is ``bench_training.py``'s results (its ``shipped_shared`` configuration, the
    settings of ``python -m agents.train``); None leaves the SB3 row out.
    """
    from benchmarks.docs_text import held_to_text

    lines = ["| trainer | env runners | envs per runner | agent-steps/s | first iteration (s) |",
             "|---|---|---|---|---|"]
    for row in result["rllib"]:
        lines.append(f"| RLlib PPO, shared policy | {row['num_env_runners']} | {row['envs_per_runner']} | "
                     f"{row['agent_steps_per_s']:,.0f} | {row['first_iteration_wall_s']:.1f} |")
    if training is not None:
        sb3 = training["shipped_shared"]
        lo, hi = sb3["trial_range_agent_steps_per_s"]
        lines.append(f"| SB3 PPO (`python -m agents.train --trainer sb3`, from `benchmarks/results_training.json`) | - | "
                     f"{sb3['n_grids']} grids | {sb3['trial_median_agent_steps_per_s']:,.0f} (median of "
                     f"{len(sb3['trials'])} trials, {lo:,.0f}–{hi:,.0f}) | - |")
        lean = training.get("lean", {}).get("default")
        if lean:
            lo, hi = lean["trial_range_agent_steps_per_s"]
            lines.append(f"| lean PPO loop (`python -m agents.train`, the same settings and file) | - | "
                         f"{lean['settings']['n_grids']} grids | {lean['trial_median_agent_steps_per_s']:,.0f} (median "
                         f"of {len(lean['trials'])} trials, {lo:,.0f}–{hi:,.0f}) | - |")
    learn = result.get("learning")
    if learn:
        lines += ["", f"Learning check: the shared policy after {learn['agent_steps']:,} agent-steps "
                  f"({learn['iterations']} iterations, {learn['num_env_runners']} env runners, "
                  f"{learn['train_wall_s']:.0f} s of training; mean episode return "
                  f"{_num(learn['first_episode_return_mean'])} in the first iteration that ended an episode, "
                  f"{_num(learn['last_episode_return_mean'])} in the last), preset {learn['preset']}, "
                  f"seed {learn['eval_seed']}:", "",
                  *([f"Held to: RLlib PPO, {held_to_text(learn['held_to'])}; droop, nothing. The episode cost is "
                     "the common cost (the env's default weights) for both.", ""] if learn.get("held_to") else []),
                  "| scenario | worst \\|V − V_ref\\| (% V_ref): RLlib PPO | droop | episode cost (V²): RLlib PPO | droop |",
                  "|---|---|---|---|---|"]
        for sc, row in learn["scenarios"].items():
            lines.append(f"| {sc} | {row['rllib']['v_max_dev_pct']:.3f} | {row['droop']['v_max_dev_pct']:.3f} | "
                         f"{row['rllib']['episode_cost']:.3g} | {row['droop']['episode_cost']:.3g} |")
    lines.append("")
    la0, la1 = result["load_average_start"], result["load_average_end"]
    lines.append(f"ray {result['ray']}, Python {result['python']}, {result['cpus']} CPUs, measured "
                 f"{result['when']}{' (--quick)' if result['quick'] else ''}; load average (1 min) {la0[0]:g} at the "
                 f"start, {la1[0]:g} at the end.")
    if training is not None:
        lines.append(f"The SB3 row: `bench_training.py`, {training['generated']}, load average "
                     f"{training['load_average_1_5_15'][0]:g} at the start.")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runners", type=int, nargs="+", default=[0, 1, 2], help="env runner counts (default: 0 1 2)")
    p.add_argument("--iterations", type=int, default=4, help="PPO iterations per RLlib run (default: 4)")
    p.add_argument("--train-batch", type=int, default=1024, help="env steps per PPO update (default: 1024)")
    p.add_argument("--envs-per-runner", type=int, default=8, help="envs each env runner steps (default: 8)")
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance (default: 2)")
    p.add_argument("--quick", action="store_true", help="2 iterations of 256 env steps (a check, not a measurement)")
    p.add_argument("--learn-steps", type=int, default=200_000,
                   help="agent-steps of the learning check with 2 env runners (0 skips it; default: 200000)")
    p.add_argument("--out", default="", help="JSON file to write (default: print only)")
    p.add_argument("--table-from", default="", help="results JSON to tabulate instead of measuring")
    p.add_argument("--training", default=str(ROOT / "benchmarks" / "results_training.json"),
                   help="bench_training.py's results, for the table's SB3 row ('' leaves it out)")
    ns = p.parse_args(argv)
    if ns.table_from:
        result = json.loads(Path(ns.table_from).read_text())
        training = json.loads(Path(ns.training).read_text()) if ns.training and Path(ns.training).is_file() else None
        print(table(result, training))
        return 0
    if ns.quick:
        ns.iterations, ns.train_batch, ns.learn_steps = 2, 256, 0
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import ray

    from agents.rllib_train import init_ray

    rows, load_start = [], [round(x, 2) for x in os.getloadavg()]
    with tempfile.TemporaryDirectory(prefix="mg_bench_rllib_") as tmp:
        workdir = Path(tmp)
        init_ray(num_cpus=ns.num_cpus, log_to_driver=False, _temp_dir=str(workdir / "ray"))
        try:
            for runners in ns.runners:
                rows.append(bench_rllib(runners, ns.iterations, ns.train_batch, workdir, ns.envs_per_runner))
                print(json.dumps(rows[-1]), file=sys.stderr)
            learning = learning_check(ns.learn_steps, 2, workdir) if ns.learn_steps else None
        finally:
            ray.shutdown()
    result = {"benchmark": "bench_rllib", "ray": ray.__version__, "python": platform.python_version(),
              "cpus": os.cpu_count(), "quick": ns.quick, "load_average_start": load_start,
              "load_average_end": [round(x, 2) for x in os.getloadavg()],
              "rllib": rows, "learning": learning,
              "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    text = json.dumps(result, indent=1)
    if ns.out:
        Path(ns.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
