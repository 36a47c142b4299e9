"""Train a parameter-sharing RL agent on the same scenarios as the baselines.

    python -m agents.train --preset paper --timesteps 1000000
    python -m agents.train --preset paper --timesteps 1000000 --critic central

Every inverter is driven by one shared network from its own observation (see
:mod:`agents.shared_vec_env`); with ``--critic central`` PPO's critic sees the whole grid's state
while the actor still sees only its own observation (:mod:`agents.central_critic`). The run
writes the checkpoint (default ``checkpoints/<algo>_<critic>[_<scenario>]_<preset>.zip`` under
the current directory; evaluated with ``mg-eval run <path>``), the actor's weights beside it
(``<same stem>.npz``: inference without torch, :mod:`agents.export_actors`) and a training
summary (``<same stem>.train.json``: arguments, wall time, agent-steps per second, mean episode
return over training). The policy is named by its file (``my_ppo.zip`` runs as ``my_ppo``), so
a checkpoint you train never takes the name of a shipped one (``ppo-shared-paper``), whose runs
``mg-eval`` keeps apart. A progress bar on stderr shows agent-steps, agent-steps per second and
the mean episode return (``--no-progress`` hides it). Torch runs on ``--torch-threads`` threads
(default 1: the networks are small, so more threads gain little on an idle machine, and torch's
default of one per core slowed training down many times over on a 2-core machine that other
processes shared). A centralised-critic run saves
its trained actor as a plain shared-PPO checkpoint (:func:`deployable_actor`): deployed, each
inverter has only its own observation, so the critic is not part of the policy.

The defaults are the settings that learn here: the training reward with R = 0.2, an initial
log-std of -1.5, and PPO with rollouts of 64 steps over 64 grids (20 480 agent-steps) and
minibatches of 2048, large enough that the update keeps up with the batched simulator.

PPO trains with the lean loop of :mod:`agents.lean_ppo` by default (``--trainer auto`` or
``lean``): SB3's algorithm and checkpoint format on the simulator's arrays, several times
faster than SB3's own ``learn`` (``--trainer sb3``; SAC and TD3 always use it).
``--pretrain dmpc`` first clones the batched Koopman-DMPC into the actor and refines it with
DAgger (:mod:`agents.imitation`; the ``--bc-*``, ``--dagger-*``, ``--critic-epochs`` and
``--pretrain-log-std`` options), then PPO fine-tunes it; the pretraining's env steps count in
``--timesteps``. ``--eval-every N`` evaluates the deterministic actor at every multiple of N
agent-steps on fixed episodes of ``--eval-scenario`` (the test split) and writes the curve into
the summary.
"""

from __future__ import annotations

import argparse
import json
import time
import zipfile
from dataclasses import asdict, fields, replace
from pathlib import Path

from mg_envs.sim.observation import OBS_FIELDS

from agents.train_args import (  # noqa: F401 (the names users import from agents.train)
    ALGOS, CRITICS, PAPER_COST_SCALE_V2, PAPER_GRID, PRETRAIN, TRAINERS, TrainArgs, check_args, env_keywords,
    grid_tag,
)


def make_model(args: TrainArgs, env):
    """The SB3 model of ``args`` on ``env`` (a :class:`SharedPolicyVecEnv`, possibly wrapped)."""
    from stable_baselines3 import PPO, SAC, TD3

    if args.algo == "ppo":
        policy_kwargs = {"net_arch": args.hidden_sizes, "log_std_init": args.log_std_init}
        policy = "MlpPolicy"
        if args.critic == "central":
            from agents.central_critic import CentralCriticPolicy

            policy = CentralCriticPolicy
            policy_kwargs["actor_dim"] = env.get_attr("layout")[0]["actor_dim"]
        return PPO(policy, env, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                   learning_rate=args.learning_rate, gamma=args.gamma, seed=args.seed, verbose=0, device="cpu",
                   policy_kwargs=policy_kwargs)
    cls = {"sac": SAC, "td3": TD3}[args.algo]
    return cls("MlpPolicy", env, gamma=args.gamma, seed=args.seed, verbose=0, device="cpu", learning_starts=1000)


def make_env(args: TrainArgs):
    """The monitored parameter-sharing VecEnv of ``args``, seeded with ``args.seed``."""
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.shared_vec_env import SharedPolicyVecEnv

    env = VecMonitor(SharedPolicyVecEnv(args.n_grids, global_state=args.critic == "central", **env_keywords(args)))
    env.seed(args.seed)
    return env


def deployable_actor(model, args: TrainArgs):
    """A plain shared-PPO model (observation ``[obs_i | id_i]``) holding the trained actor of a
    centralised-critic ``model``: at run time only the actor acts, and this file loads and runs
    like every shared-PPO checkpoint. Its critic is a fresh own-observation one (the centralised
    critic needs the global state, which a deployed inverter does not have)."""
    import torch

    plain_args = replace(args, critic="shared", n_grids=1, batch_size=args.n_steps)
    plain = make_model(plain_args, make_env(plain_args))
    src, dst = model.policy, plain.policy
    with torch.no_grad():
        dst.mlp_extractor.policy_net.load_state_dict(src.mlp_extractor.policy_net.state_dict())
        dst.action_net.load_state_dict(src.action_net.state_dict())
        dst.log_std.copy_(src.log_std)
    plain.num_timesteps = model.num_timesteps
    return plain


class Progress:
    """The training's bar on stderr (agent-steps, their rate, the mean episode return) and its
    curve: the mean training return of the last 100 episodes (per inverter) after each rollout.
    ``show=False`` records the curve without a bar."""

    def __init__(self, args: TrainArgs, show: bool):
        self.args, self.curve, self.bar = args, [], None
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=args.timesteps, desc=f"training {args.name}", unit=" agent-steps",
                            unit_scale=True, mininterval=1.0, dynamic_ncols=True)

    def steps(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def phase(self, name: str | None) -> None:
        """Show the pretraining phase in the bar's description (None: PPO, the plain description)."""
        if self.bar is not None:
            self.bar.set_description(f"training {self.args.name}" + (f" [{name}]" if name else ""))

    def rollout_end(self, agent_steps: int, mean_return: float | None) -> None:
        if mean_return is None:
            return
        self.curve.append([int(agent_steps), float(mean_return)])
        if self.bar is not None:
            self.bar.set_postfix_str(f"mean episode return {mean_return:.4g}", refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _sb3_callback(progress: Progress):
    """An SB3 callback feeding ``progress`` from SB3's own loop."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Feed(BaseCallback):
        def _on_rollout_end(self) -> None:
            buf = self.model.ep_info_buffer
            progress.rollout_end(self.num_timesteps, sum(ep["r"] for ep in buf) / len(buf) if buf else None)

        def _on_step(self) -> bool:
            progress.steps(self.training_env.num_envs)
            return True

    return Feed()


class Evaluator:
    """The deterministic actor's mean return on fixed episodes of ``args.eval_scenario`` (training
    reward), recorded as ``[agent_steps, mean return, failed episodes]``; seconds in ``seconds``."""

    def __init__(self, args: TrainArgs):
        from agents.evaluation import EvalSpec

        keywords = env_keywords(args)
        del keywords["scenario"]
        self.spec = EvalSpec(args.eval_scenario, args.eval_episodes, global_state=args.critic == "central", **keywords)
        self.curve: list[list] = []
        self.seconds = 0.0

    def __call__(self, model, label: str = "") -> None:
        t0 = time.perf_counter()
        out = self.spec(model.policy)
        self.curve.append([int(model.num_timesteps), float(out["returns"].mean()), int(out["failed"].sum()), label])
        self.seconds += time.perf_counter() - t0


def _chunk(args: TrainArgs, done: int) -> int:
    """Agent-steps to train before the next evaluation: up to the next multiple of ``eval_every``
    (so that runs with and without pretraining are evaluated at the same budgets), or to the end."""
    left = args.timesteps - done
    if not args.eval_every:
        return left
    return min(left, args.eval_every - done % args.eval_every)


def _pretrain(args: TrainArgs, model, lean, progress: Progress, evaluate: Evaluator | None) -> dict:
    """The DMPC pretraining through ``lean``'s collection, evaluated after each phase; its record."""
    from agents.imitation import pretrain

    def after_phase(record: dict) -> None:
        if evaluate is not None:
            evaluate(model, record["phase"])

    record = pretrain(lean, args, on_step=progress.steps, on_phase=progress.phase, log=after_phase,
                      on_rollout_end=progress.rollout_end)
    progress.phase(None)
    return record


def _train_lean(args: TrainArgs, model, env, progress: Progress, evaluate: Evaluator | None) -> dict:
    """PPO with :class:`agents.lean_ppo.LeanPPO` (after the DMPC pretraining when asked); the summary's extras."""
    from agents.lean_ppo import LeanPPO

    lean = LeanPPO(model, env, seed=args.seed)
    extra: dict = {}
    if evaluate is not None:
        evaluate(model, "start")
    if args.pretrain == "dmpc":
        extra["pretrain"] = _pretrain(args, model, lean, progress, evaluate)
    while model.num_timesteps < args.timesteps:
        chunk = _chunk(args, model.num_timesteps)
        lean.learn(chunk, on_step=progress.steps, on_rollout_end=progress.rollout_end)
        if evaluate is not None:
            evaluate(model, "ppo")
    extra["timing_s"] = {k: round(v, 3) for k, v in lean.timing.items()}
    return extra


def _train_sb3(args: TrainArgs, model, env, progress: Progress, evaluate: Evaluator | None) -> dict:
    """SB3's own ``learn`` (after the DMPC pretraining, run by the lean loop's collection, when asked)."""
    extra: dict = {}
    if evaluate is not None:
        evaluate(model, "start")
    if args.pretrain == "dmpc":
        from agents.lean_ppo import LeanPPO

        extra["pretrain"] = _pretrain(args, model, LeanPPO(model, env.venv, seed=args.seed), progress, evaluate)
    callback = _sb3_callback(progress)
    while model.num_timesteps < args.timesteps:
        chunk = _chunk(args, model.num_timesteps)
        model.learn(total_timesteps=chunk, progress_bar=False, callback=callback, reset_num_timesteps=False)
        if evaluate is not None:
            evaluate(model, args.algo)
    return extra


def train(args: TrainArgs, progress: bool = True) -> Path:
    """Train, save the checkpoint, its actor file and its ``.train.json`` summary; returns the
    checkpoint path. ``progress`` shows a bar on stderr (agent-steps, their rate, mean return)."""
    import torch

    from agents.export_actors import export_actor

    check_args(args)
    torch.set_num_threads(args.torch_threads)
    if args.reuse_memory:
        from agents.lean_ppo import reuse_freed_memory

        reuse_freed_memory()
    if args.loop == "lean":
        from agents.shared_vec_env import SharedPolicyVecEnv

        env = SharedPolicyVecEnv(args.n_grids, global_state=args.critic == "central", **env_keywords(args))
        env.seed(args.seed)
    else:
        env = make_env(args)
    model = make_model(args, env)
    evaluate = Evaluator(args) if args.eval_every else None
    bar = Progress(args, progress)
    t0 = time.perf_counter()
    try:
        extra = (_train_lean if args.loop == "lean" else _train_sb3)(args, model, env, bar, evaluate)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    out = args.checkpoint_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    (deployable_actor(model, args) if args.critic == "central" else model).save(str(out))
    meta = {"algo": args.algo, "name": out.stem, "settings": args.settings_tag, "agent_id": True,
            "critic": args.critic, "global_state": args.critic == "central", "obs_fields": list(OBS_FIELDS),
            "train": asdict(replace(args, out=str(out.name)))}
    with zipfile.ZipFile(out, "a") as zf:
        zf.writestr("mg_envs.json", json.dumps(meta))
    export_actor(out)
    eval_s = evaluate.seconds if evaluate is not None else 0.0
    summary = {"name": out.stem, "settings": args.settings_tag, "checkpoint": out.name, "train": meta["train"],
               "loop": args.loop, "agent_steps": int(model.num_timesteps), "wall_s": round(wall, 2),
               "evaluation_s": round(eval_s, 2),
               "agent_steps_per_s": round(model.num_timesteps / max(wall - eval_s, 1e-9), 1),
               "mean_episode_return_per_rollout": bar.curve, **extra}
    if evaluate is not None:
        summary["evaluation"] = {"scenario": args.eval_scenario, "seeds": evaluate.spec.seeds,
                                 "columns": ["agent_steps", "mean_return", "failed_episodes", "after"],
                                 "curve": evaluate.curve}
    out.with_suffix(".train.json").write_text(json.dumps(summary, indent=1) + "\n")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.train", description=__doc__.splitlines()[0])
    for f in fields(TrainArgs):
        flag = f"--{f.name.replace('_', '-')}"
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                                help=f"{f.metadata['help']} (default: {f.default!r})")
            continue
        parser.add_argument(flag, type=type(f.default), default=f.default,
                            help=f"{f.metadata['help']} (default: {f.default!r})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    ns = vars(parser.parse_args(argv))
    progress = not ns.pop("no_progress")
    args = TrainArgs(**ns)
    try:
        check_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    out = train(args, progress=progress)
    print(f"{out} (policy {out.stem}: mg-eval run {out}); actor {out.with_suffix('.npz').name}, summary "
          f"{out.with_suffix('.train.json').name} beside it")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
