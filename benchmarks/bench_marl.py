#!/usr/bin/env python
"""Agent-steps per second of the MARL paths, measured in one run: the batched TorchRL env against the
SB3 VecEnv, the generic wrappers as users run them, MAPPO on the TorchRL env and BenchMARL.

    PYTHONPATH=. python benchmarks/bench_marl.py --out benchmarks/results_marl.json
    PYTHONPATH=. python benchmarks/bench_marl.py --quick --out /tmp/results_marl.json   # a check that it runs
    PYTHONPATH=. python benchmarks/bench_marl.py --table-from benchmarks/results_marl.json

One JSON object goes to stdout (and ``--out``), progress to stderr. Every path steps the paper grid
on the randomized training split (``random_train``) with a random policy, torch on one thread:

* ``env_step``: the batched TorchRL env (:class:`agents.torchrl_env.MicrogridTorchRLEnv`, 64 rows:
  uniform actions from ``torch.rand`` set into the tensordict, then ``step_and_maybe_reset``, what
  ``rollout`` does) against the SB3 VecEnv over the same simulator
  (:class:`agents.shared_vec_env.SharedPolicyVecEnv`, 64 grids, uniform actions from numpy),
  the two measured in alternating trials so that both see the same load; the ratio of the medians
  is the TorchRL env's share of the SB3 path (target at least 0.5);
* ``torchrl_collector``: TorchRL's collector with ``RandomPolicy`` on the batched env;
* ``wrappers``: the libraries' own PettingZoo wrappers on ``microgrid_v0`` as their docs run them:
  TorchRL's ``PettingZooWrapper`` under a collector, Tianshou 2's ``PettingZooEnv`` (the AEC form)
  in a ``DummyVectorEnv`` of 8 under its collector (``random=True``), SuperSuit's vector env as
  an SB3 VecEnv of 64 copies, skrl's wrapper (it needs ``observation_spaces`` / ``action_spaces``
  dicts: without them the error is recorded, and a subclass that adds them is measured beside it);
  a library that is not installed is recorded as skipped;
* ``mappo``: ``python -m agents.mappo``'s training loop (collection and update) with its defaults
  for a few iterations, agent-steps per second from the second iteration on;
* ``benchmarl``: BenchMARL's MAPPO on the batched env (:mod:`agents.benchmarl_task`) and, for
  comparison, on TorchRL's ``PettingZooWrapper`` (BenchMARL steps a non-batched env in a
  SerialEnv), with MLPs of 64-64 and 10 epochs as ``agents.mappo``: run with ``--benchmarl-python``
  (BenchMARL needs its own venv; default ``.venv-benchmarl/bin/python`` when it exists) as a
  subprocess of this run (``--part own-venv``), which also measures Tianshou 2 when this venv
  lacks it (the ``all`` extra leaves Tianshou out).

The SB3 *training* throughput is not measured here: ``bench_training.py`` measures it
(``benchmarks/results_training.json``) and :func:`table` quotes it beside MAPPO's, so the docs show
one SB3 training figure from one file. Benchmarks print numbers; they never assert.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

SCENARIO = "random_train"
TARGET_RATIO = 0.5
BENCHMARL_PYTHON = ROOT / ".venv-benchmarl" / "bin" / "python"


def log(msg: str) -> None:
    print(f"[bench_marl {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def rate(steps: int, seconds: float) -> float:
    return round(steps / seconds, 1)


def summary(rates: list[float]) -> dict:
    return {"trials": rates, "median_agent_steps_per_s": round(float(np.median(rates)), 1),
            "range_agent_steps_per_s": [min(rates), max(rates)]}


# ------------------------------------------------------------------ the batched env against the SB3 VecEnv
def env_step(grids: int, steps: int, trials: int) -> dict:
    import torch

    from agents.shared_vec_env import SharedPolicyVecEnv
    from agents.torchrl_env import MicrogridTorchRLEnv

    sb3 = SharedPolicyVecEnv(grids, scenario=SCENARIO)
    sb3.seed(0)
    sb3.reset()
    rng = np.random.default_rng(0)
    trl = MicrogridTorchRLEnv(grids, scenario=SCENARIO)
    trl.set_seed(0)
    td = trl.reset()
    n = trl.n_agents

    def run_sb3(k: int) -> float:
        t0 = time.perf_counter()
        for _ in range(k):
            sb3.step(rng.uniform(-1, 1, (sb3.num_envs, 1)).astype(np.float32))
        return time.perf_counter() - t0

    def run_trl(k: int) -> float:
        nonlocal td
        t0 = time.perf_counter()
        for _ in range(k):
            td.set(("agents", "action"), torch.rand(grids, n, 1) * 2 - 1)
            _, td = trl.step_and_maybe_reset(td)
        return time.perf_counter() - t0

    run_sb3(10), run_trl(10)  # warm-up
    a, b = [], []
    for _ in range(trials):  # alternating: both see the same load
        a.append(rate(steps * grids * n, run_sb3(steps)))
        b.append(rate(steps * grids * n, run_trl(steps)))
    out = {"grids": grids, "agents": n, "steps_per_trial": steps, "sb3_vecenv": summary(a), "torchrl_env": summary(b)}
    out["ratio_torchrl_to_sb3"] = round(out["torchrl_env"]["median_agent_steps_per_s"]
                                        / out["sb3_vecenv"]["median_agent_steps_per_s"], 3)
    out["target_ratio"] = TARGET_RATIO
    out["met"] = out["ratio_torchrl_to_sb3"] >= TARGET_RATIO
    return out


def torchrl_collector(grids: int, batches: int, steps: int) -> dict:
    from torchrl.envs.utils import RandomPolicy

    from agents.torchrl_env import MicrogridTorchRLEnv, make_collector

    env = MicrogridTorchRLEnv(grids, scenario=SCENARIO)
    frames = grids * steps
    collector = make_collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=frames,
                               total_frames=frames * (batches + 1))
    collector.set_seed(0)
    it = iter(collector)
    next(it)  # warm-up
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    wall = time.perf_counter() - t0
    collector.shutdown()
    return {"grids": grids, "frames_per_batch": frames, "batches": batches,
            "agent_steps_per_s": rate(batches * frames * env.n_agents, wall)}


# ------------------------------------------------------------------ the generic wrappers
def timed_wrapper(fn) -> dict:
    """Run ``fn() -> (agent_steps, seconds)``; a missing library or a failure is recorded, not raised."""
    try:
        steps, seconds = fn()
    except ImportError as e:
        return {"skipped": f"not installed: {e}"}
    except Exception as e:  # noqa: BLE001 - a benchmark records what a user would hit
        return {"error": f"{type(e).__name__}: {e}"}
    return {"agent_steps": steps, "agent_steps_per_s": rate(steps, seconds)}


def torchrl_pettingzoo_wrapper(steps: int):
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import RandomPolicy

    from agents.torchrl_env import make_collector
    from mg_envs import microgrid_v0

    env = PettingZooWrapper(env=microgrid_v0.parallel_env(scenario=SCENARIO), use_mask=False, return_state=True)
    collector = make_collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=steps,
                               total_frames=2 * steps)
    it = iter(collector)
    next(it)
    t0 = time.perf_counter()
    next(it)
    wall = time.perf_counter() - t0
    collector.shutdown()
    return steps * 5, wall


def tianshou(steps: int):
    import tianshou
    from tianshou.algorithm import PPO
    from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
    from tianshou.algorithm.multiagent.marl import MultiAgentOnPolicyAlgorithm
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, PettingZooEnv
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic
    from torch.distributions import Independent, Normal

    from mg_envs import microgrid_v0

    if int(tianshou.__version__.split(".")[0]) < 2:
        raise ImportError(f"Tianshou {tianshou.__version__} (this benchmark runs Tianshou 2's API)")

    def make_env():
        return PettingZooEnv(microgrid_v0.env(scenario=SCENARIO))

    env = make_env()
    actor = ContinuousActorProbabilistic(preprocess_net=Net(state_shape=9, hidden_sizes=[64, 64]), action_shape=1,
                                         unbounded=True)
    policy = ProbabilisticActorPolicy(actor=actor, dist_fn=lambda ls: Independent(Normal(*ls), 1),
                                      action_space=env.action_space, action_scaling=False)
    shared = PPO(policy=policy, critic=ContinuousCritic(preprocess_net=Net(state_shape=9, hidden_sizes=[64, 64])),
                 optim=AdamOptimizerFactory(lr=3e-4))
    algorithm = MultiAgentOnPolicyAlgorithm(algorithms=[shared] * len(env.agents), env=env)
    envs = DummyVectorEnv([make_env for _ in range(8)])
    envs.seed(0)
    collector = Collector(algorithm, envs, VectorReplayBuffer(2 * steps, 8))
    collector.reset()
    collector.collect(n_step=steps // 4, random=True)
    t0 = time.perf_counter()
    collector.collect(n_step=steps, random=True)
    return steps, time.perf_counter() - t0  # an AEC step is one agent's step


def supersuit_sb3(grids: int, steps: int):
    import supersuit as ss

    from mg_envs import microgrid_v0

    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(microgrid_v0.parallel_env(scenario=SCENARIO)), grids,
                                 num_cpus=0, base_class="stable_baselines3")
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        venv.step(rng.uniform(-1, 1, (venv.num_envs, 1)).astype(np.float32))
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (venv.num_envs, 1)).astype(np.float32))
    return steps * venv.num_envs, time.perf_counter() - t0


def skrl(steps: int):
    import torch
    from skrl.envs.wrappers.torch import wrap_env

    from mg_envs import microgrid_v0

    cls = microgrid_v0.raw_env  # skrl reads its observation_spaces / action_spaces dicts
    env = wrap_env(cls(scenario=SCENARIO), wrapper="pettingzoo", verbose=False)
    env.reset()
    agents = list(env.possible_agents)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step({a: torch.rand(1, 1) * 2 - 1 for a in agents})
        if any(t.any() for t in term.values()) or any(t.any() for t in trunc.values()):
            env.reset()
    return steps * len(agents), time.perf_counter() - t0


def wrappers(quick: bool) -> dict:
    k = 1 if quick else 4
    out = {
        "torchrl_pettingzoo_wrapper": timed_wrapper(lambda: torchrl_pettingzoo_wrapper(100 * k)),
        "tianshou_pettingzoo_env": timed_wrapper(lambda: tianshou(500 * k)),
        "supersuit_sb3_vecenv": timed_wrapper(lambda: supersuit_sb3(64, 25 * k)),
        "skrl_pettingzoo_wrapper": timed_wrapper(lambda: skrl(100 * k)),
    }
    return out


# ------------------------------------------------------------------ training
def mappo(quick: bool) -> dict:
    from agents.mappo import MappoArgs, train

    args = MappoArgs(scenario=SCENARIO, iterations=3 if quick else 5, n_envs=16 if quick else 64)
    result = train(args, log=lambda line: log("mappo " + line))
    keep = ("n_agents", "agent_steps_per_iteration", "agent_steps_per_s", "collection_share", "history")
    return {"args": result["args"], **{k: result[k] for k in keep}}


def _benchmarl_mappo(task, rows: int, steps: int, iters: int) -> dict:
    """BenchMARL's MAPPO on ``task``: ``iters`` iterations of ``rows x steps`` frames, 10 epochs of
    minibatches of at most 512 frames and MLPs of 64-64 (as agents.mappo), without evaluation."""
    import csv

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    folder = Path(tempfile.mkdtemp(prefix="bench_marl_benchmarl_"))
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_iters, cfg.max_n_frames = iters, None
    cfg.on_policy_n_envs_per_worker = rows
    cfg.on_policy_collected_frames_per_batch = rows * steps
    cfg.on_policy_minibatch_size = min(512, rows * steps)
    cfg.on_policy_n_minibatch_iters = 10 * rows * steps // cfg.on_policy_minibatch_size
    cfg.evaluation, cfg.loggers, cfg.render, cfg.checkpoint_interval, cfg.create_json = False, ["csv"], False, 0, False
    cfg.save_folder = str(folder)
    model = MlpConfig.get_from_yaml()
    model.num_cells = [64, 64]
    exp = Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=model,
                     critic_model_config=model, seed=0, config=cfg)
    exp.run()

    def timer(name: str) -> list[float]:
        (path,) = folder.glob(f"*/*/scalars/timers_{name}_time.csv")
        with path.open() as f:
            return [round(float(row[1]), 3) for row in csv.reader(f)]

    per_iter = rows * steps * len(exp.group_map["agents"])
    it, coll = timer("iteration")[1:], timer("collection")[1:]  # the first iteration is warm-up
    return {"rows": rows, "frames_per_batch": rows * steps, "iterations": iters, "iteration_s": it,
            "collection_s": coll, "agent_steps_per_s": rate(len(it) * per_iter, sum(it)) if it else None,
            "collection_agent_steps_per_s": rate(len(coll) * per_iter, sum(coll)) if coll else None}


def wrapper_task_class():
    """A BenchMARL task of the same scenario on TorchRL's ``PettingZooWrapper``, as a BenchMARL user
    would write one without the batched env. BenchMARL pickles its task, so the class is made a
    global of this module (benchmarl is imported only here, in its own venv)."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    from agents.benchmarl_task import MicrogridTaskClass
    from mg_envs import microgrid_v0

    class PettingZooWrapperTask(MicrogridTaskClass):
        def get_env_fun(self, num_envs, continuous_actions, seed, device):
            config = dict(self.config)

            def make():
                pz = microgrid_v0.parallel_env(**config)
                return PettingZooWrapper(env=pz, use_mask=False, return_state=True, seed=seed, device=device,
                                         group_map={"agents": list(pz.possible_agents)})

            return make

        def max_steps(self, env):
            return microgrid_v0.parallel_env(**self.config).max_cycles

    PettingZooWrapperTask.__module__, PettingZooWrapperTask.__qualname__ = __name__, "PettingZooWrapperTask"
    globals()["PettingZooWrapperTask"] = PettingZooWrapperTask
    return PettingZooWrapperTask


def own_venv_part(quick: bool) -> dict:
    """What runs in BenchMARL's venv: BenchMARL's MAPPO on the batched env and, for comparison, on
    TorchRL's PettingZooWrapper (not batched: BenchMARL steps it in a SerialEnv); Tianshou 2."""
    import benchmarl
    import torchrl

    from agents.benchmarl_task import MicrogridTask

    config = {"scenario": SCENARIO, "reward_weights": {"r": 0.2}}
    rows, steps, iters = (16, 32, 3) if quick else (64, 64, 4)
    out = {"benchmarl": benchmarl.__version__, "torchrl": torchrl.__version__}
    out["batched_env"] = _benchmarl_mappo(MicrogridTask.RANDOM_TRAIN.get_task(config), rows, steps, iters)
    wrapper_rows = 4 if quick else 8  # a SerialEnv of PettingZooWrappers: few rows, or it takes minutes
    out["pettingzoo_wrapper"] = _benchmarl_mappo(wrapper_task_class()("RANDOM_TRAIN", config), wrapper_rows, steps, 3)
    out["tianshou_pettingzoo_env"] = timed_wrapper(lambda: tianshou(500 if quick else 2000))
    return out


def own_venv(python: str, quick: bool) -> dict:
    """:func:`own_venv_part` in BenchMARL's venv (``python``), as a subprocess of this run."""
    if not python:
        return {"skipped": "no BenchMARL venv (--benchmarl-python; bash .ci/test builds .venv-benchmarl)"}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "own_venv.json"
        cmd = [python, str(Path(__file__).resolve()), "--part", "own-venv", "--out", str(out)] + (
            ["--quick"] if quick else [])
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=str(ROOT), env=env)
        if done.returncode != 0 or not out.is_file():
            last = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit status {done.returncode}"
            return {"error": last}
        return json.loads(out.read_text())


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in ("torch", "torchrl", "tensordict", "stable_baselines3", "pettingzoo", "tianshou", "supersuit", "skrl"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


# ------------------------------------------------------------------ the docs' table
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer trials, steps and iterations (a check, not a measurement)")
    p.add_argument("--trials", type=int, default=5, help="alternating trials of the two env paths (default: 5)")
    p.add_argument("--out", default="", help="also write the JSON to this file")
    p.add_argument("--benchmarl-python", default=str(BENCHMARL_PYTHON) if BENCHMARL_PYTHON.exists() else "",
                   help="the Python of a venv with BenchMARL ('' skips it; default: .venv-benchmarl/bin/python if it exists)")
    p.add_argument("--part", choices=("all", "own-venv"), default="all", help=argparse.SUPPRESS)
    p.add_argument("--table-from", default="", help="print the docs' table of this results file instead of measuring")
    p.add_argument("--training", default=str(ROOT / "benchmarks" / "results_training.json"),
                   help="bench_training.py's results, for the table's SB3 training row ('' leaves it out)")
    ns = p.parse_args(argv)
    if ns.table_from:
        training = json.loads(Path(ns.training).read_text()) if ns.training else None
        print(table(json.loads(Path(ns.table_from).read_text()), training))
        return 0
    if ns.trials < 1:
        p.error(f"--trials {ns.trials}: expected at least 1")
    import torch

    torch.set_num_threads(1)
    if ns.part == "own-venv":  # BenchMARL prints progress to stdout: the result goes to --out
        Path(ns.out).write_text(json.dumps(own_venv_part(ns.quick)))
        return 0
    res = {"quick": ns.quick, "scenario": SCENARIO, "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "load_average_start": load(),
           "versions": versions()}
    trials = 2 if ns.quick else ns.trials
    res["env_step"] = env_step(64, 50 if ns.quick else 200, trials)
    log(f"env step: TorchRL {res['env_step']['torchrl_env']['median_agent_steps_per_s']:,.0f}, SB3 VecEnv "
        f"{res['env_step']['sb3_vecenv']['median_agent_steps_per_s']:,.0f} agent-steps/s (load {load()})")
    res["torchrl_collector"] = torchrl_collector(64, 2 if ns.quick else 5, 64)
    log(f"TorchRL collector: {res['torchrl_collector']['agent_steps_per_s']:,.0f} agent-steps/s")
    res["wrappers"] = wrappers(ns.quick)
    log(f"wrappers: {json.dumps(res['wrappers'])}")
    res["mappo"] = mappo(ns.quick)
    log(f"MAPPO: {res['mappo']['agent_steps_per_s']} agent-steps/s")
    res["benchmarl"] = own_venv(ns.benchmarl_python, ns.quick)
    log(f"BenchMARL venv: {res['benchmarl']}")
    # Tianshou 2 is not in the all extra (deepdiff): measured in BenchMARL's venv when missing here
    ts = res["benchmarl"].pop("tianshou_pettingzoo_env", None)
    if "skipped" in res["wrappers"]["tianshou_pettingzoo_env"] and ts is not None:
        res["wrappers"]["tianshou_pettingzoo_env"] = {**ts, "venv": "benchmarl"}
    res["load_average_end"] = load()
    text = json.dumps(res, indent=1)
    print(text)
    if ns.out:
        Path(ns.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
