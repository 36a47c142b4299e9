"""Train PPO with RLlib on the PettingZoo env, on this machine or on a Ray cluster.

    python -m agents.rllib_train --preset paper --timesteps 200000 --num-env-runners 2 \
        --out agents/checkpoints/rllib_ppo_shared_paper
    python -m agents.rllib_train --address auto --num-env-runners 32 --cpus-per-runner 1 ...

The env is ``mg_envs.microgrid_v0.parallel_env`` behind RLlib's ``ParallelPettingZooEnv`` (new
API stack). By default every inverter is driven by one shared network from its own observation
(``--policies shared``); ``--policies per-inverter`` trains one network per inverter. The
output folder is an RLlib checkpoint plus an ``mg_envs.json`` file; ``mg-eval run <folder>``
evaluates it like any other policy (see :mod:`agents.rllib_policy`). Needs the ``rllib`` extra.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from mg_envs.sim.observation import OBS_FIELDS

ENV_NAME = "mg_envs_microgrid_v0"
POLICY_MODES = ("shared", "per-inverter")
SHARED_MODULE = "shared"
#: file written beside RLlib's own checkpoint files; agents.rllib_policy reads it
META_FILE = "mg_envs.json"
CHECKPOINT_FORMAT = "rllib"
RLLIB_EXTRA_HINT = "pip install torch==2.13.0 'mg-envs[rllib]'"


@dataclass(frozen=True)
class RLlibTrainArgs:
    """Arguments of an RLlib training run; each field's help becomes its ``--help`` line."""

    scenario: str = field(default="random", metadata={"help": "training scenario (the randomized training split by default)"})
    preset: str = field(default="paper", metadata={"help": "parameter preset"})
    grid: str = field(default="", metadata={"help": "grid name or file (empty: the paper's 5-inverter grid)"})
    timesteps: int = field(default=200_000, metadata={"help": "total agent-steps to sample (every inverter step counts)"})
    seed: int = field(default=0, metadata={"help": "seed of the env runners' env resets, torch and numpy"})
    policies: str = field(default="shared", metadata={"help": "shared (one network for every inverter) or per-inverter"})
    num_env_runners: int = field(default=0, metadata={"help": "remote env runners (0: sample in the driver process)"})
    envs_per_runner: int = field(default=8, metadata={"help": "envs stepped together by each env runner (and by the driver with 0 runners)"})
    cpus_per_runner: float = field(default=1.0, metadata={"help": "CPUs Ray reserves for each remote env runner"})
    torch_threads: int = field(default=1, metadata={"help": "torch threads in the driver and in each env runner (more only slow the small network down)"})
    address: str = field(default="", metadata={"help": "Ray cluster address ('auto', 'ray://host:10001'); empty: a local Ray instance"})
    train_batch: int = field(default=1024, metadata={"help": "env steps per PPO update (agent-steps = this x inverters)"})
    minibatch: int = field(default=256, metadata={"help": "PPO minibatch size"})
    epochs: int = field(default=10, metadata={"help": "PPO epochs per update"})
    lr: float = field(default=3e-4, metadata={"help": "learning rate"})
    gamma: float = field(default=0.98, metadata={"help": "discount factor"})
    r_weight: float = field(default=0.2, metadata={"help": "weight R of the (u_k - u_{k-1})^2 term of the training reward (the env default 5 does not learn; see docs/agents.md)"})
    log_std_init: float = field(default=-1.5, metadata={"help": "initial log standard deviation of the Gaussian actions"})
    out: str = field(default="agents/checkpoints/rllib_ppo_shared_paper", metadata={"help": "checkpoint folder"})


def check_args(args: RLlibTrainArgs) -> None:
    """Refuse arguments that cannot run, naming the argument, its value and what was expected."""
    if args.policies not in POLICY_MODES:
        raise ValueError(f"--policies {args.policies!r}: expected one of {', '.join(POLICY_MODES)}")
    for name in ("timesteps", "train_batch", "minibatch", "epochs", "envs_per_runner", "torch_threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)}: expected an integer >= 1")
    if args.num_env_runners < 0:
        raise ValueError(f"--num-env-runners {args.num_env_runners}: expected an integer >= 0")
    if args.cpus_per_runner <= 0:
        raise ValueError(f"--cpus-per-runner {args.cpus_per_runner}: expected a number > 0")
    envs = max(args.num_env_runners, 1) * args.envs_per_runner
    if args.train_batch < envs:
        raise ValueError(f"--train-batch {args.train_batch}: expected at least one env step per env, "
                         f">= {envs} ({max(args.num_env_runners, 1)} runner(s) x {args.envs_per_runner} envs)")


def env_config(args: RLlibTrainArgs) -> dict:
    """Keywords of ``microgrid_v0.parallel_env`` for this run."""
    config = {"scenario": args.scenario, "preset": args.preset, "reward_weights": {"r": args.r_weight}}
    if args.grid:
        config["grid"] = args.grid
    return config


def runner_seed(seed: int, worker_index: int) -> int:
    """The env seed for RLlib's reset seed ``seed`` on env runner ``worker_index``.

    RLlib seeds env i of runner w with ``config.seed + w + i``, so env 1 of runner 1 and env 0
    of runner 2 would replay the same episodes; (seed, w) names every (runner, env) pair once.
    """
    return int(np.random.SeedSequence([int(seed), int(worker_index)]).generate_state(1)[0])


def make_env(config):
    """RLlib's env creator: the PettingZoo parallel env behind ``ParallelPettingZooEnv``.

    ``config`` is RLlib's env context (a dict of :func:`env_config` plus ``torch_threads``,
    with the runner's ``worker_index``). Seeded resets go through :func:`runner_seed`.
    ``torch_threads`` is set in the process that creates the env (every env runner does): on a
    64-64 MLP torch's default of one thread per core only adds contention (an RLlib iteration
    took 3x longer with it on 2 busy cores).
    """
    import torch
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from mg_envs.microgrid_v0 import parallel_env

    worker_index = int(getattr(config, "worker_index", 0) or 0)
    config = dict(config)
    threads = config.pop("torch_threads", None)
    if threads:
        torch.set_num_threads(int(threads))

    class RunnerSeededEnv(ParallelPettingZooEnv):
        def __init__(self, env):
            super().__init__(env)
            # in inverter order: the wrapper lists a set, whose order changes with PYTHONHASHSEED
            # from process to process (and with it which agent gets which exploration draw)
            self.agents = list(env.possible_agents)
            self.possible_agents = list(env.possible_agents)

        def reset(self, *, seed=None, options=None):
            return super().reset(seed=None if seed is None else runner_seed(seed, worker_index), options=options)

    return RunnerSeededEnv(parallel_env(**config))


def module_ids(agents: list[str], policies: str) -> dict[str, str]:
    """Agent name -> RLModule id: one shared module, or one per inverter (named after it)."""
    return {a: (SHARED_MODULE if policies == "shared" else a) for a in agents}


def _map_shared(agent_id, episode=None, **kwargs):
    return SHARED_MODULE


def _map_own(agent_id, episode=None, **kwargs):
    return agent_id


def build_config(args: RLlibTrainArgs, agents: list[str]):
    """The PPOConfig of a run (new API stack, torch, one learner in the driver)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    from agents.rllib_module import LOG_STD_INIT_KEY, MicrogridPPOModule

    model_config = {"fcnet_hiddens": [64, 64], "fcnet_activation": "tanh", "vf_share_layers": False,
                    "free_log_std": True, LOG_STD_INIT_KEY: args.log_std_init}
    ids = sorted(set(module_ids(agents, args.policies).values()))
    specs = {m: RLModuleSpec(module_class=MicrogridPPOModule, model_config=dict(model_config)) for m in ids}
    return (
        PPOConfig()
        .framework("torch")
        .environment(ENV_NAME, env_config={**env_config(args), "torch_threads": args.torch_threads})
        .env_runners(num_env_runners=args.num_env_runners, num_envs_per_env_runner=args.envs_per_runner,
                     num_cpus_per_env_runner=args.cpus_per_runner, rollout_fragment_length="auto")
        .learners(num_learners=0)
        .multi_agent(policies=set(ids), policy_mapping_fn=_map_shared if args.policies == "shared" else _map_own,
                     policies_to_train=ids)
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs=specs))
        .training(gamma=args.gamma, lr=args.lr, lambda_=0.95, clip_param=0.2, entropy_coeff=0.0,
                  vf_loss_coeff=0.5, grad_clip=0.5, train_batch_size_per_learner=args.train_batch,
                  minibatch_size=args.minibatch, num_epochs=args.epochs)
        .debugging(seed=args.seed, log_level="ERROR")
    )


def init_ray(address: str = "", **kwargs) -> None:
    """Connect to the cluster at ``address``, or start a local Ray instance.

    A local instance has no dashboard and listens on the loopback interface only; keywords go
    to ``ray.init``. Nothing happens when Ray is already initialised.
    """
    try:
        import ray
    except ImportError as exc:
        raise ImportError(f"RLlib training needs the rllib extra: {RLLIB_EXTRA_HINT}") from exc
    if ray.is_initialized():
        return
    # RLlib batches agents in set order, which follows the process's string hash seed: one
    # seed for every worker process makes runs with remote env runners repeatable
    runtime_env = dict(kwargs.pop("runtime_env", None) or {})
    runtime_env["env_vars"] = {"PYTHONHASHSEED": os.environ.get("PYTHONHASHSEED", "0"),
                               **runtime_env.get("env_vars", {})}
    kwargs["runtime_env"] = runtime_env
    if address:
        ray.init(address=address, **kwargs)
    else:
        ray.init(**{"include_dashboard": False, "_node_ip_address": "127.0.0.1", **kwargs})


def train(args: RLlibTrainArgs, log=print) -> Path:
    """Train until ``args.timesteps`` agent-steps are sampled; save the checkpoint folder ``args.out``.

    Ray must be initialised (:func:`init_ray`) or is started locally. Returns the folder.
    """
    check_args(args)
    try:
        import ray
        from ray.tune.registry import register_env
    except ImportError as exc:
        raise ImportError(f"RLlib training needs the rllib extra: {RLLIB_EXTRA_HINT}") from exc
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, EPISODE_RETURN_MEAN, NUM_ENV_STEPS_SAMPLED_LIFETIME

    import torch

    from mg_envs.microgrid_v0 import parallel_env

    torch.set_num_threads(args.torch_threads)
    probe = parallel_env(**env_config(args))
    agents = list(probe.possible_agents)
    init_ray(args.address)
    register_env(ENV_NAME, make_env)
    algo = build_config(args, agents).build_algo()
    history = []
    agent_steps = 0
    t0 = time.perf_counter()
    try:
        while agent_steps < args.timesteps:
            result = algo.train()
            runners = result.get(ENV_RUNNER_RESULTS, {})
            agent_steps = int(runners.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0)) * len(agents)
            ret = runners.get(EPISODE_RETURN_MEAN)
            row = {"iteration": int(result["training_iteration"]), "agent_steps": agent_steps,
                   "wall_s": round(time.perf_counter() - t0, 3),
                   # null when no episode ended in this iteration (RLlib reports NaN)
                   "episode_return_mean": float(ret) if ret is not None and np.isfinite(ret) else None}
            history.append(row)
            log(json.dumps(row))
        out = Path(args.out).resolve()
        out.mkdir(parents=True, exist_ok=True)
        algo.save_to_path(str(out))
    finally:
        algo.stop()
    name = f"rllib-ppo-{args.policies}-{args.preset}" + (f"-{Path(args.grid).stem}" if args.grid else "")
    meta = {"format": CHECKPOINT_FORMAT, "algo": "ppo", "name": name, "policies": args.policies,
            "modules": module_ids(agents, args.policies), "agents": agents, "ray": ray.__version__,
            "obs_fields": list(OBS_FIELDS),
            "train": asdict(args), "history": history}
    (out / META_FILE).write_text(json.dumps(meta, indent=1))
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agents.rllib_train", description=__doc__.splitlines()[0])
    for f in fields(RLlibTrainArgs):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                       help=f"{f.metadata['help']} (default: {f.default!r})")
    return p


def main(argv=None) -> int:
    p = parser()
    ns = p.parse_args(argv)
    args = RLlibTrainArgs(**vars(ns))
    try:
        check_args(args)
    except ValueError as exc:
        p.error(str(exc))
    if argv is None and "PYTHONHASHSEED" not in os.environ:
        # the driver samples too (always with 0 env runners) and RLlib's agent order follows the
        # string hash seed, fixed only at interpreter start: restart once with a fixed one
        os.environ["PYTHONHASHSEED"] = "0"
        os.execv(sys.executable, [sys.executable, "-m", "agents.rllib_train", *sys.argv[1:]])
    try:
        init_ray(args.address)
    except ImportError as exc:
        p.exit(1, f"{p.prog}: {exc}\n")
    import ray

    try:
        out = train(args)
    finally:
        ray.shutdown()
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
