"""Imitation of Koopman-DMPC by the shared PPO actor: behaviour cloning, then DAgger.

``python -m agents.train --pretrain dmpc`` starts PPO from an actor that already acts like the
batched Koopman-DMPC (:mod:`baselines.batched_dmpc`, the per-inverter OSQP controller's actions
in one compiled call for every grid and inverter):

1. **Behaviour cloning.** The DMPC drives the training env (``--scenario``, the randomized
   training split by default) for ``bc_steps`` agent-steps; every state is stored with the
   DMPC's action, and the actor's mean is fitted to those actions (mean squared error, Adam).
2. **DAgger.** ``dagger_rounds`` times: the actor's own Gaussian policy (the one PPO will start
   from: its mean plus the exploration noise of ``log_std``) drives the env for
   ``dagger_steps`` agent-steps, the DMPC labels every state the actor visited, the states join
   the dataset and the actor is fitted again on all of it. Cloning alone sees only the states
   the DMPC visits; the learner's mistakes lead elsewhere, and DAgger labels those states too.
3. **Critic warm-up.** After each phase the critic is fitted to the GAE(lambda) returns of the
   rollout just collected, so that PPO's first advantages are not the noise of a random critic
   (which would push the cloned actor anywhere).

Then PPO fine-tunes both networks as usual. Every env step of steps 1 and 2 counts as agent-steps
of the run (the progress bar, the budget ``--timesteps`` and the summary include them).

The DMPC labels a state from its own memory (the input it holds and its offset-free
disturbance estimate, which it updates from its one-step predictions). When the learner acts,
the input applied is the learner's, so after every step :class:`DmpcExpert` sets the DMPC's
held input to the applied one and shifts its predictions by the model's input gain times the
difference (:func:`follow_applied_inputs`): the DMPC then labels each state as if it had been
in control up to it with the learner's inputs. When the learner does act as the DMPC, the
labels are the DMPC's own actions (``tests/test_imitation.py``).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from agents.fast_tanh import sequential_forward

__all__ = ["DmpcExpert", "follow_applied_inputs", "fit_actor", "fit_critic", "pretrain", "actor_mse"]


# ----------------------------------------------------------------------------- the expert
def follow_applied_inputs(dmpc, u_applied_v: np.ndarray) -> None:
    """Make a :class:`~baselines.batched_dmpc.BatchedKoopmanDmpc` hold the inputs that were applied
    (``u_applied_v``, (n_envs, n_inv) V) instead of the ones it chose, and shift its one-step
    predictions of [V, V_bar] by its model's input gain times the difference, so that its next
    disturbance estimate compares the measurement with the prediction for the applied input.

    The one place that reads and writes the DMPC's private per-entry state (``_state`` with the
    kernel's ``_S_*`` columns, and ``_cb``); a public method of the DMPC would replace it.
    """
    from baselines.batched_dmpc import _S_HAS_PRED, _S_PRED_N, _S_PRED_V, _S_U

    st = dmpc._state
    du = np.where(st[:, :, _S_HAS_PRED] != 0.0, u_applied_v - st[:, :, _S_U], 0.0)
    st[:, :, _S_PRED_V] += dmpc._cb[:, 0] * du
    st[:, :, _S_PRED_N] += dmpc._cb[:, 1] * du
    st[:, :, _S_U] = u_applied_v


class DmpcExpert:
    """The batched Koopman-DMPC labelling the states of a :class:`~agents.shared_vec_env.SharedPolicyVecEnv`.

    Args:
        env: the training env (reset before :meth:`start`); its every step must pass through
            :meth:`label` and :meth:`after_step`.
        preset: the shipped Koopman models of this preset (the env's preset).
        **kwargs: settings of :func:`~baselines.batched_dmpc.batched_koopman_dmpc_policy`
            (default: the offset-free formulation, the scenario's horizon, as ``koopman-dmpc``).
    """

    def __init__(self, env, preset: str = "paper", **kwargs):
        from baselines.batched_dmpc import batched_koopman_dmpc_policy

        self.env = env
        self.policy = batched_koopman_dmpc_policy(preset=preset, **kwargs)
        self._started = False

    def start(self) -> None:
        """Build the DMPC for the env's grids, every row at the start of an episode."""
        from mg_envs.policy import make_context

        self.policy.reset(make_context(self.env), n_envs=self.env.n_grids)
        self._started = True

    def label(self, obs: np.ndarray) -> np.ndarray:
        """The DMPC's actions (num_envs,) float32 for the env's observations (num_envs, dim)."""
        if not self._started:
            raise RuntimeError("DmpcExpert.label before start(): reset the env, then call start()")
        env = self.env
        own = obs.reshape(env.n_grids, env.n_inv, -1)[..., : env.layout["own"]]
        return self.policy.act_batch(own).reshape(-1)

    def after_step(self, ended_rows: np.ndarray) -> None:
        """After the env's step: hold the applied inputs, start the rows that ended afresh."""
        follow_applied_inputs(self.policy, self.env.core.u)
        self.policy.reset_rows(ended_rows)

    @property
    def failures(self) -> int:
        """QPs that failed since :meth:`start` (each held the last input)."""
        return self.policy.total_failures


# ----------------------------------------------------------------------------- the fits
def _actor_mean(policy, obs: torch.Tensor, pi_in: slice) -> torch.Tensor:
    return sequential_forward(policy.action_net, sequential_forward(policy.mlp_extractor.policy_net, obs[:, pi_in])).reshape(-1)


def _critic(policy, obs: torch.Tensor, vf_in: slice) -> torch.Tensor:
    return sequential_forward(policy.value_net, sequential_forward(policy.mlp_extractor.value_net, obs[:, vf_in])).reshape(-1)


def _fit(params, loss_of: Callable[[torch.Tensor], torch.Tensor], n: int, epochs: int, batch_size: int, lr: float,
         gen: torch.Generator) -> float:
    """Minibatch Adam on ``loss_of(indices)``; returns the mean loss of the last epoch."""
    opt = torch.optim.Adam(params, lr=lr, fused=True)
    last = float("nan")
    for _ in range(epochs):
        perm = torch.randperm(n, generator=gen)
        total, count = 0.0, 0
        for s in range(0, n, batch_size):
            idx = perm[s:s + batch_size]
            loss = loss_of(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        last = total / count
    return last


def fit_actor(policy, obs: torch.Tensor, labels: torch.Tensor, epochs: int, batch_size: int, lr: float,
              gen: torch.Generator) -> float:
    """Fit the actor's mean (``action_net(policy_net(obs))``) to ``labels`` (mean squared error)."""
    from agents.lean_ppo import extractor_inputs

    pi_in, _ = extractor_inputs(policy)
    params = list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
    return _fit(params, lambda idx: torch.nn.functional.mse_loss(_actor_mean(policy, obs[idx], pi_in), labels[idx]),
                len(obs), epochs, batch_size, lr, gen)


def fit_critic(policy, obs: torch.Tensor, returns: torch.Tensor, epochs: int, batch_size: int, lr: float,
               gen: torch.Generator) -> float:
    """Fit the critic (``value_net(value latent(obs))``) to ``returns`` (mean squared error)."""
    from agents.lean_ppo import extractor_inputs

    _, vf_in = extractor_inputs(policy)
    params = list(policy.mlp_extractor.value_net.parameters()) + list(policy.value_net.parameters())
    return _fit(params, lambda idx: torch.nn.functional.mse_loss(_critic(policy, obs[idx], vf_in), returns[idx]),
                len(obs), epochs, batch_size, lr, gen)


def actor_mse(policy, obs: torch.Tensor, labels: torch.Tensor) -> float:
    """Mean squared difference between the actor's clipped mean action and ``labels``."""
    from agents.lean_ppo import extractor_inputs

    pi_in, _ = extractor_inputs(policy)
    with torch.inference_mode():
        return float(((_actor_mean(policy, obs, pi_in).clamp(-1, 1) - labels) ** 2).mean())


# ----------------------------------------------------------------------------- the procedure
def pretrain(lean, args, on_step: Callable[[int], None] | None = None,
             on_phase: Callable[[str], None] | None = None, log: Callable[[dict], None] | None = None,
             on_rollout_end: Callable[[int, float | None], None] | None = None) -> dict:
    """Behaviour cloning then DAgger of the DMPC into ``lean.policy`` (a :class:`~agents.lean_ppo.LeanPPO`
    on the training env), with the critic's warm-up; returns a summary (dataset sizes, losses,
    agent-steps and seconds per phase).

    ``args`` is an :class:`agents.train.TrainArgs` (its ``preset`` and pretraining fields:
    ``bc_steps``, ``dagger_rounds``, ``dagger_steps``, ``bc_epochs``, ``bc_batch_size``,
    ``bc_lr``, ``critic_epochs``, ``pretrain_log_std``), checked by :func:`agents.train.check_args`.
    The policy's log-std is set to ``pretrain_log_std`` first: the DAgger rollouts explore as
    PPO will from then on.

    The rollouts are ``lean.collect`` rollouts (``lean.n_steps`` steps of every agent), so the
    phases' agent-steps are whole rollouts: ``bc_steps`` and ``dagger_steps`` are rounded up to
    them. ``on_step`` is passed to ``collect`` (the progress bar), ``on_phase(name)`` is called
    as each phase starts, ``log(record)`` after each fit, ``on_rollout_end(agent_steps, mean
    return of the last 100 episodes)`` after each rollout (as :meth:`LeanPPO.learn`'s).
    """
    policy, env = lean.policy, lean.env
    per_rollout = lean.n_steps * env.num_envs
    gen = torch.Generator().manual_seed(int(lean.gen.initial_seed()) + 1)
    with torch.no_grad():
        policy.log_std.fill_(float(args.pretrain_log_std))
    lean.reset()
    expert = DmpcExpert(env, preset=args.preset_name)
    expert.start()
    data_obs: list[torch.Tensor] = []
    data_lab: list[torch.Tensor] = []
    summary: dict = {"phases": []}

    def run_phase(name: str, agent_steps: int, expert_acts: bool) -> None:
        if on_phase is not None:
            on_phase(name)
        t0, steps0 = time.perf_counter(), lean.model.num_timesteps
        n_roll = max(1, -(-agent_steps // per_rollout))
        critic_loss = float("nan")
        for _ in range(n_roll):
            last_v, last_d = lean.collect(on_step, expert=expert, expert_acts=expert_acts)
            if on_rollout_end is not None and lean.episode_returns:
                on_rollout_end(int(lean.model.num_timesteps), float(np.mean(lean.episode_returns)))
            data_obs.append(lean.buf_obs.reshape(per_rollout, -1).clone())
            data_lab.append(lean.buf_label.reshape(-1).clone())
            if args.critic_epochs:
                _, ret = lean.advantages(last_v, last_d)
                critic_loss = fit_critic(policy, lean.buf_obs.reshape(per_rollout, -1), ret.reshape(-1),
                                         args.critic_epochs, args.bc_batch_size, args.bc_lr, gen)
        obs, lab = torch.cat(data_obs), torch.cat(data_lab)
        before = actor_mse(policy, obs, lab)
        actor_loss = fit_actor(policy, obs, lab, args.bc_epochs, args.bc_batch_size, args.bc_lr, gen)
        record = {"phase": name, "agent_steps": int(lean.model.num_timesteps - steps0), "dataset": int(len(obs)),
                  "actor_mse_before_fit": before, "actor_mse_after_fit": actor_mse(policy, obs, lab),
                  "actor_train_loss": actor_loss, "critic_loss": critic_loss,
                  "seconds": round(time.perf_counter() - t0, 3)}
        summary["phases"].append(record)
        if log is not None:
            log(record)

    run_phase("bc", args.bc_steps, expert_acts=True)
    for k in range(args.dagger_rounds):
        run_phase(f"dagger{k + 1}", args.dagger_steps, expert_acts=False)
    summary["agent_steps"] = int(sum(p["agent_steps"] for p in summary["phases"]))
    summary["dataset"] = int(summary["phases"][-1]["dataset"])
    summary["dmpc_failures"] = int(expert.failures)
    summary["seconds"] = round(sum(p["seconds"] for p in summary["phases"]), 3)
    summary["mean_episode_return"] = float(np.mean(lean.episode_returns)) if lean.episode_returns else None
    lean.episode_returns.clear()  # PPO's mean return counts its own episodes only
    return summary
