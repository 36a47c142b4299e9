"""Train a parameter-sharing RL agent on the same scenarios as the baselines.

    python -m agents.train --algo ppo --scenario random --preset paper --timesteps 200000 \
        --out agents/checkpoints/ppo_shared_paper.zip

Every inverter is driven by one shared network from its own observation (see
:mod:`agents.shared_vec_env`); the checkpoint is evaluated with ``mg-eval run <path>``.
"""

from __future__ import annotations

import argparse
import json
import zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path


@dataclass(frozen=True)
class TrainArgs:
    """Arguments of a training run; each field's help becomes its ``--help`` line."""

    algo: str = field(default="ppo", metadata={"help": 'stable-baselines3 algorithm: ppo, sac or td3'})
    scenario: str = field(default="random", metadata={"help": 'training scenario (the randomized training split by default)'})
    preset: str = field(default="paper", metadata={"help": 'parameter preset'})
    timesteps: int = field(default=200_000, metadata={"help": 'total agent-steps (every inverter step counts)'})
    n_grids: int = field(default=8, metadata={"help": 'microgrids simulated in parallel'})
    seed: int = field(default=0, metadata={"help": 'seed of the env generators and of the network initialisation'})
    r_weight: float = field(default=0.2, metadata={"help": 'weight R of the (u_k - u_{k-1})^2 term of the training reward (the env default is 5: with exploration noise that large a penalty teaches PPO to park u at a bound, where clipping makes u constant; evaluation always reports the common metrics)'})
    log_std_init: float = field(default=-1.5, metadata={"help": "initial log standard deviation of PPO's Gaussian actions (exp(-1.5) = 0.22, about 3.8 V)"})
    out: str = field(default="agents/checkpoints/ppo_shared_paper.zip", metadata={"help": 'checkpoint path'})


def train(args: TrainArgs):
    import torch
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.shared_vec_env import SharedPolicyVecEnv

    torch.set_num_threads(1)
    env = VecMonitor(SharedPolicyVecEnv(args.n_grids, scenario=args.scenario, preset=args.preset,
                                        reward_weights={"r": args.r_weight}))
    env.seed(args.seed)
    if args.algo == "ppo":
        model = PPO("MlpPolicy", env, n_steps=128, batch_size=256, learning_rate=3e-4, gamma=0.98,
                    seed=args.seed, verbose=0, device="cpu", policy_kwargs={"net_arch": [64, 64], "log_std_init": args.log_std_init})
    else:
        cls = {"sac": SAC, "td3": TD3}[args.algo]
        model = cls("MlpPolicy", env, seed=args.seed, verbose=0, device="cpu", learning_starts=1000)
    model.learn(total_timesteps=args.timesteps, progress_bar=False)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(str(out))
    meta = {"algo": args.algo, "name": f"{args.algo}-shared", "agent_id": True, "train": asdict(args)}
    with zipfile.ZipFile(out, "a") as zf:
        zf.writestr("mg_envs.json", json.dumps(meta))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.train", description=__doc__.splitlines()[0])
    for f in fields(TrainArgs):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                            help=f"{f.metadata['help']} (default: {f.default})")
    ns = parser.parse_args(argv)
    if ns.algo not in ("ppo", "sac", "td3"):
        parser.error(f"--algo {ns.algo!r}: expected ppo, sac or td3")
    out = train(TrainArgs(**vars(ns)))
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
