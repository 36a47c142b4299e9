"""MAPPO on the batched TorchRL env: TorchRL's multi-agent PPO recipe, read top to bottom.

    python -m agents.mappo                                   # 10 iterations of 64 grids x 64 steps
    python -m agents.mappo --scenario faults/trip --iterations 30 --summary mappo.json
    python -m agents.mappo --n-envs 4 --n-steps 16 --iterations 2 --minibatch 32 --epochs 2   # a smoke run

The recipe of TorchRL's multi-agent PPO tutorial on :class:`agents.torchrl_env.MicrogridTorchRLEnv`:

* actor: a :class:`torchrl.modules.MultiAgentMLP` shared by the inverters (``share_params``),
  each reading its own observation (``centralised=False``), giving the mean of a TanhNormal on
  [-1, 1] with a learned state-independent log-std (``--log-std-init``, as the SB3 agents);
* critic: a shared :class:`MultiAgentMLP` with ``centralised=True``: every agent's value is computed
  from all observations (the state), MAPPO's centralised critic;
* :class:`torchrl.objectives.ClipPPOLoss` with GAE (per agent: the env gives per-agent rewards and
  done flags), minibatches sampled without replacement from each rollout, Adam, gradient clipping.

The env defaults are the settings that learn on this env (the training reward with R = 0.2,
gamma 0.98); one iteration collects ``n_envs x n_steps`` row-steps (``x inverters`` agent-steps,
20 480 with the defaults, as ``python -m agents.train``) and then runs ``epochs`` passes of
minibatches of ``minibatch`` row-steps. A tripped inverter's transitions are trained on like the
others (its action is ignored and its reward is 0 while it is out). Throughput is agent-steps per
second of the whole loop (collection and update), from the second iteration on (the first
compiles numba kernels and warms torch up).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch


@dataclass(frozen=True)
class MappoArgs:
    """Arguments of a MAPPO run; each field's help becomes its ``--help`` line."""

    scenario: str = field(default="random_train", metadata={"help": "training scenario (the randomized training split by default)"})
    preset: str = field(default="paper", metadata={"help": "parameter preset"})
    grid: str = field(default="", metadata={"help": "grid (empty: the paper's 14-bus grid)"})
    max_cycles: int = field(default=0, metadata={"help": "control steps per episode (0: the scenario's duration, 100 steps of 0.1 s)"})
    n_envs: int = field(default=64, metadata={"help": "microgrid rows of the batched env"})
    n_steps: int = field(default=64, metadata={"help": "steps per row and iteration (a batch is n_envs x n_steps row-steps)"})
    iterations: int = field(default=10, metadata={"help": "collection + update iterations"})
    minibatch: int = field(default=512, metadata={"help": "row-steps per minibatch (x inverters agent-steps)"})
    epochs: int = field(default=10, metadata={"help": "passes over each batch"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam learning rate"})
    gamma: float = field(default=0.98, metadata={"help": "discount factor per control step"})
    lmbda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip_epsilon: float = field(default=0.2, metadata={"help": "PPO's clipping range"})
    entropy_coef: float = field(default=0.0, metadata={"help": "entropy bonus weight"})
    max_grad_norm: float = field(default=1.0, metadata={"help": "gradient norm clipping"})
    hidden: int = field(default=64, metadata={"help": "units per hidden layer (two layers, tanh)"})
    log_std_init: float = field(default=-1.5, metadata={"help": "initial log-std of the actions before tanh (exp(-1.5) = 0.22)"})
    r_weight: float = field(default=0.2, metadata={"help": "weight R of the (u_k - u_{k-1})^2 term of the training reward"})
    seed: int = field(default=0, metadata={"help": "seed of the env rows (seed + r) and of torch"})
    torch_threads: int = field(default=1, metadata={"help": "torch's intra-op threads (1: the networks are small)"})


def check_args(args: MappoArgs) -> None:
    """Raise ValueError naming the field of an argument out of range."""
    for name in ("n_envs", "n_steps", "iterations", "minibatch", "epochs", "hidden", "torch_threads"):
        value = getattr(args, name)
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"{name}={value!r}: expected an integer >= 1")
    if not (isinstance(args.max_cycles, int) and args.max_cycles >= 0):
        raise ValueError(f"max_cycles={args.max_cycles!r}: expected an integer >= 1, or 0 for the scenario's duration")
    if args.minibatch > args.n_envs * args.n_steps:
        raise ValueError(f"minibatch={args.minibatch} is larger than a batch of n_envs x n_steps = "
                         f"{args.n_envs * args.n_steps} row-steps; expected at most that")
    for name in ("gamma", "lmbda"):
        value = getattr(args, name)
        if not 0 < value <= 1:
            raise ValueError(f"{name}={value!r}: expected a number in (0, 1]")
    for name in ("learning_rate", "clip_epsilon", "max_grad_norm"):
        if not getattr(args, name) > 0:
            raise ValueError(f"{name}={getattr(args, name)!r}: expected a positive number")
    if args.entropy_coef < 0:
        raise ValueError(f"entropy_coef={args.entropy_coef!r}: expected a number >= 0")
    if args.seed < 0:
        raise ValueError(f"seed={args.seed!r}: expected an integer >= 0")


def make_env(args: MappoArgs):
    """The batched env of ``args`` with the running episode return per agent,
    ``("agents", "episode_reward")``, seeded with ``args.seed``."""
    from torchrl.envs import RewardSum, TransformedEnv

    from agents.torchrl_env import MicrogridTorchRLEnv

    base = MicrogridTorchRLEnv(args.n_envs, scenario=args.scenario, preset=args.preset, grid=args.grid or None,
                               max_cycles=args.max_cycles or None, reward_weights={"r": args.r_weight})
    base.set_seed(args.seed)
    return TransformedEnv(base, RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")],
                                          reset_keys=["_reset"]))


class StateIndependentScale(torch.nn.Module):
    """``loc -> (loc, exp(log_std))``: a learned log-std shared by every agent and state."""

    def __init__(self, log_std_init: float):
        super().__init__()
        self.log_std = torch.nn.Parameter(torch.full((1,), float(log_std_init)))

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return loc, self.log_std.exp().expand_as(loc)


def make_modules(args: MappoArgs, env):
    """(policy, critic): the shared actor with its TanhNormal and the centralised critic."""
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal

    n, obs_dim = env.base_env.n_agents, env.observation_spec["agents", "observation"].shape[-1]
    spec = env.full_action_spec_unbatched["agents", "action"]

    def mlp(centralised: bool):
        return MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=1, n_agents=n, centralised=centralised,
                             share_params=True, depth=2, num_cells=args.hidden, activation_class=torch.nn.Tanh)

    actor_net = torch.nn.Sequential(mlp(False), StateIndependentScale(args.log_std_init))
    actor = TensorDictModule(actor_net, in_keys=[("agents", "observation")], out_keys=[("agents", "loc"), ("agents", "scale")])
    policy = ProbabilisticActor(actor, in_keys=[("agents", "loc"), ("agents", "scale")], out_keys=[("agents", "action")],
                                spec=spec, distribution_class=TanhNormal,
                                distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
                                return_log_prob=True, log_prob_key=("agents", "sample_log_prob"))
    critic = TensorDictModule(mlp(True), in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")])
    return policy, critic


def train(args: MappoArgs, log=print) -> dict:
    """Run MAPPO with ``args``; returns the summary (arguments, wall times, agent-steps per second,
    mean episode return of the episodes that ended in each iteration) with the trained ``policy``
    and ``critic``."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    from agents.torchrl_env import make_collector

    check_args(args)
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    env = make_env(args)
    policy, critic = make_modules(args, env)
    n = env.base_env.n_agents
    frames = args.n_envs * args.n_steps
    collector = make_collector(env, policy, frames_per_batch=frames, total_frames=frames * args.iterations)
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames), sampler=SamplerWithoutReplacement(),
                          batch_size=args.minibatch)
    loss = ClipPPOLoss(actor_network=policy, critic_network=critic, clip_epsilon=args.clip_epsilon,
                       entropy_coeff=args.entropy_coef, normalize_advantage=False)
    loss.set_keys(reward=("agents", "reward"), action=("agents", "action"), value=("agents", "state_value"),
                  sample_log_prob=("agents", "sample_log_prob"), done=("agents", "done"),
                  terminated=("agents", "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=args.gamma, lmbda=args.lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr=args.learning_rate)
    history = []
    t_start = t_iter = time.perf_counter()
    for i, data in enumerate(collector):
        t_collected = time.perf_counter()
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
        buffer.extend(data.reshape(-1))
        for _ in range(args.epochs):
            for _ in range(frames // args.minibatch):
                out = loss(buffer.sample())
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), args.max_grad_norm)
                optim.step()
                optim.zero_grad()
        collector.update_policy_weights_()
        t_done = time.perf_counter()
        ended = data["next", "done"][..., 0]
        returns = data["next", "agents", "episode_reward"][ended]  # (episodes, agents, 1)
        row = {"iteration": i + 1, "agent_steps": (i + 1) * frames * n, "wall_s": round(t_done - t_start, 3),
               "collection_s": round(t_collected - t_iter, 3), "update_s": round(t_done - t_collected, 3),
               "episode_return_mean": round(float(returns.mean()), 4) if returns.numel() else None,
               "episodes": int(ended.sum())}
        history.append(row)
        log(f"iteration {row['iteration']}: {row['agent_steps']} agent-steps, {row['wall_s']} s, mean episode return "
            f"{row['episode_return_mean']} per agent over {row['episodes']} episodes")
        t_iter = time.perf_counter()
    collector.shutdown()
    later = history[1:]
    timed = sum(r["collection_s"] + r["update_s"] for r in later)
    rate = round(len(later) * frames * n / timed, 1) if later and timed > 0 else None
    collect = sum(r["collection_s"] for r in later)
    return {"args": asdict(args), "n_agents": n, "agent_steps_per_iteration": frames * n, "history": history,
            "agent_steps_per_s": rate, "collection_share": round(collect / timed, 3) if later and timed > 0 else None,
            "policy": policy, "critic": critic}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in fields(MappoArgs):
        parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default,
                            help=f.metadata["help"] + f" (default: {f.default!r})")
    parser.add_argument("--summary", default="", help="write the summary (without the networks) to this JSON file")
    ns = vars(parser.parse_args(argv))
    summary_path = ns.pop("summary")
    args = MappoArgs(**ns)
    try:
        check_args(args)
    except ValueError as e:
        parser.error(str(e))
    summary = train(args)
    summary = {k: v for k, v in summary.items() if k not in ("policy", "critic")}
    print(f"{summary['agent_steps_per_s']} agent-steps/s (collection and update, from iteration 2 on)")
    if summary_path:
        Path(summary_path).write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
