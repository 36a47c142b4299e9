"""PPO on the batched simulator's arrays: stable-baselines3's algorithm without its per-step overhead.

SB3's ``PPO.learn`` on :class:`agents.shared_vec_env.SharedPolicyVecEnv` spends most of its
time outside the simulator: one Python dict per sub-environment and step, one value call per
sub-environment at each truncation, a rollout buffer that converts numpy to torch minibatch by
minibatch, and an update that builds distribution objects and steps a per-parameter Adam.
:class:`LeanPPO` runs the same algorithm on the VecEnv's plain arrays
(:meth:`~agents.shared_vec_env.SharedPolicyVecEnv.step_arrays`): float32 observations straight
into a preallocated torch rollout buffer, one batched forward pass per step, the truncated rows'
values in one call, GAE over the whole buffer, and minibatches cut from one shuffled copy of
it per epoch.

It trains the policy of an SB3 ``PPO`` model (:func:`agents.train.make_model`: the same
networks, initialisation, hyperparameters and checkpoint format), so what it saves loads,
evaluates and exports (:mod:`agents.export_actors`) exactly as a checkpoint that SB3 trained.
The algorithm is SB3's, term by term:

* actions from the diagonal Gaussian ``N(mu(obs), exp(log_std))``, clipped to [-1, 1] for the
  env, stored unclipped with their log-probability;
* a truncated episode (the scenario's end) bootstraps ``gamma V(terminal obs)`` into its last
  reward, a failure (termination) does not;
* GAE(lambda) advantages and the returns ``advantages + values``;
* ``n_epochs`` passes over the rollout in random minibatches of ``batch_size``: advantages
  normalised per minibatch, the clipped surrogate, the squared-error value loss (weight
  ``vf_coef``), the entropy bonus (``ent_coef``), gradients clipped to ``max_grad_norm``, Adam
  (eps 1e-5, fused: one kernel for every parameter).

What differs is only the order of the random draws (actions and minibatches come from one
seeded torch generator), so a run is not SB3's run bit for bit, but the same seed gives the same
run. :attr:`LeanPPO.timing` splits the wall time into the env step, the policy's inference
during collection, the rollout bookkeeping (buffer, GAE) and the update.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Callable

import numpy as np
import torch

from agents.fast_tanh import sequential_forward

__all__ = ["LeanPPO", "TIMING_PARTS", "extractor_inputs", "reuse_freed_memory"]

#: the parts of :attr:`LeanPPO.timing` (seconds of wall time each)
TIMING_PARTS = ("env", "inference", "rollout", "update")
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def reuse_freed_memory() -> bool:
    """Let glibc's malloc keep freed large blocks for reuse instead of returning them to the system.

    Torch's CPU allocator has no cache: every tensor of more than 128 kB (an activation of a
    minibatch of 2048 x 64 floats is 512 kB) is a fresh ``mmap`` whose pages fault in on first
    touch and a ``munmap`` when freed. Raising glibc's mmap and trim thresholds to 1 GB
    (``mallopt``) serves them from the heap instead: the update was measured 10-20 % faster,
    the collection about 15 %. It changes the whole process's allocator and keeps its heap at
    its peak size, so :func:`agents.train.train` calls it (``--reuse-memory``, on by default)
    and a library user may. Returns False (and does nothing) where the C library is not glibc.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018 (glibc only)
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(mallopt(m_mmap_threshold, 1 << 30)) and bool(mallopt(m_trim_threshold, 1 << 30))


def extractor_inputs(policy) -> tuple[slice, slice]:
    """The observation columns the actor and the critic of an SB3 ``ActorCriticPolicy`` read:
    all of them for SB3's ``MlpExtractor``, ``[own | id]`` and ``[id | state]`` for
    :class:`agents.central_critic.SplitMlpExtractor`; ValueError for any other extractor."""
    from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor

    from agents.central_critic import SplitMlpExtractor
    from agents.shared_vec_env import OBS_DIM

    if not isinstance(policy.features_extractor, FlattenExtractor) or not policy.share_features_extractor:
        raise ValueError(f"the policy's features extractor is {type(policy.features_extractor).__name__}; expected "
                         "one shared FlattenExtractor (SB3's default for a flat Box)")
    ext = policy.mlp_extractor
    if type(ext) is SplitMlpExtractor:
        return slice(0, ext.actor_dim), slice(OBS_DIM, None)
    if type(ext) is MlpExtractor:
        return slice(None), slice(None)
    raise ValueError(f"the policy's extractor is {type(ext).__name__}; expected SB3's MlpExtractor or SplitMlpExtractor")


class LeanPPO:
    """Train ``model``'s policy (an SB3 ``PPO``) with PPO on ``env`` (a :class:`SharedPolicyVecEnv`).

    The hyperparameters are ``model``'s (``n_steps``, ``batch_size``, ``n_epochs``, ``gamma``,
    ``gae_lambda``, ``clip_range``, ``ent_coef``, ``vf_coef``, ``max_grad_norm``, the learning
    rate, ``normalize_advantage``); constant schedules only. ``seed`` seeds the action noise and
    the minibatch order. ``fast_tanh=False`` uses torch's tanh instead of :mod:`agents.fast_tanh`'s
    (for the benchmark of what the latter buys). After :meth:`learn`, ``model.num_timesteps`` counts the agent-steps and
    ``model.save`` writes an ordinary SB3 checkpoint.

    Attributes:
        timing: seconds of wall time by part (:data:`TIMING_PARTS`, and ``expert`` for the time an
            imitation expert took in :meth:`collect`), summed over every call.
        episode_returns: the returns (training reward, per inverter) of the last 100 episodes that
            ended, as SB3's ``ep_info_buffer``.
    """

    def __init__(self, model, env, seed: int = 0, fast_tanh: bool = True):
        from gymnasium import spaces

        if not (isinstance(model.action_space, spaces.Box) and model.action_space.shape == (1,)):
            raise ValueError(f"LeanPPO trains one action per agent; the model's action space is {model.action_space}")
        if env.observation_space.shape != model.observation_space.shape:
            raise ValueError(f"the env's observations {env.observation_space.shape} do not fit the model's "
                             f"{model.observation_space.shape}")
        if model.use_sde or model.clip_range_vf is not None:
            raise ValueError("LeanPPO implements PPO without state-dependent exploration and without value "
                             "clipping (SB3's defaults)")
        self.model, self.env, self.policy = model, env, model.policy
        self._pi_in, self._vf_in = extractor_inputs(model.policy)
        self.fast_tanh = bool(fast_tanh)
        self.n_steps, self.batch_size, self.n_epochs = int(model.n_steps), int(model.batch_size), int(model.n_epochs)
        self.gamma, self.gae_lambda = float(model.gamma), float(model.gae_lambda)
        self.clip_range = float(model.clip_range(1.0))
        self.ent_coef, self.vf_coef = float(model.ent_coef), float(model.vf_coef)
        self.max_grad_norm = float(model.max_grad_norm)
        self.normalize_advantage = bool(model.normalize_advantage)
        lr = float(model.lr_schedule(1.0))
        # SB3's optimizer (Adam, eps 1e-5), fused; it is the policy's, so a checkpoint saves its state
        kwargs = dict(self.policy.optimizer_kwargs)
        kwargs.setdefault("eps", 1e-5)
        self.policy.optimizer = torch.optim.Adam(self.policy.parameters(), lr=lr, fused=True, **kwargs)
        self.params = list(self.policy.parameters())
        self.gen = torch.Generator().manual_seed(int(seed))
        e, d = env.num_envs, env.observation_space.shape[0]
        t = self.n_steps
        self.buf_obs = torch.zeros((t, e, d))
        self.buf_act = torch.zeros((t, e))
        self.buf_logp = torch.zeros((t, e))
        self.buf_val = torch.zeros((t, e))
        self.buf_rew = torch.zeros((t, e))
        self.buf_start = torch.zeros((t, e))
        self.timing = dict.fromkeys(TIMING_PARTS, 0.0)
        self.episode_returns: deque[float] = deque(maxlen=100)
        self._obs: np.ndarray | None = None
        self._starts = np.ones(e, dtype=np.float32)
        self._ep_ret = np.zeros(e)

    # ---------------------------------------------------------------- networks
    def _mean(self, obs: torch.Tensor) -> torch.Tensor:
        """mu (B,) of observations (B, dim): the policy's own modules, tanh by :mod:`agents.fast_tanh`."""
        p, f = self.policy, self.fast_tanh
        return sequential_forward(p.action_net, sequential_forward(p.mlp_extractor.policy_net, obs[:, self._pi_in], f),
                                  f).reshape(-1)

    def _value(self, obs: torch.Tensor) -> torch.Tensor:
        p, f = self.policy, self.fast_tanh
        return sequential_forward(p.value_net, sequential_forward(p.mlp_extractor.value_net, obs[:, self._vf_in], f),
                                  f).reshape(-1)

    def _mean_and_value(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._mean(obs), self._value(obs)

    # ---------------------------------------------------------------- collection
    def reset(self) -> None:
        """Start every grid afresh (the env's seeds apply), as SB3's first ``learn`` does."""
        self._obs = self.env.reset()
        self._starts[:] = 1.0
        self._ep_ret[:] = 0.0

    def collect(self, on_step: Callable[[int], None] | None = None, expert=None,
                expert_acts: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Fill the rollout buffer (``n_steps`` steps of every agent); returns (last values, last dones).

        ``expert`` (imitation, :class:`agents.imitation.DmpcExpert`) labels every state visited:
        ``expert.label(obs)`` before each step fills :attr:`buf_label` (n_steps, num_envs) and
        ``expert.after_step(ended_rows)`` follows the step. With ``expert_acts`` the expert's
        labels are the actions taken (no exploration noise; ``buf_logp`` is then meaningless),
        otherwise the policy's own Gaussian acts, as in PPO.
        """
        if self._obs is None:
            self.reset()
        env, timing = self.env, self.timing
        if expert is not None and not hasattr(self, "buf_label"):
            self.buf_label = torch.zeros_like(self.buf_act)
        n = env.n_inv
        log_std = self.policy.log_std.detach().reshape(())
        std = float(log_std.exp())
        logp_const = float(log_std) + _HALF_LOG_2PI
        self.policy.set_training_mode(False)
        for t in range(self.n_steps):
            t0 = time.perf_counter()
            obs_t = self.buf_obs[t]
            obs_t.copy_(torch.from_numpy(self._obs))
            with torch.inference_mode():
                mu, v = self._mean_and_value(obs_t)
                eps = torch.randn(mu.shape, generator=self.gen)
                act = mu + std * eps
            if expert is not None:
                te = time.perf_counter()
                label = torch.from_numpy(expert.label(self._obs))
                self.buf_label[t] = label
                timing["expert"] = timing.get("expert", 0.0) + time.perf_counter() - te
                t0 += time.perf_counter() - te
                if expert_acts:
                    act = label
                    eps = (act - mu) / std
            self.buf_act[t] = act
            self.buf_logp[t] = -0.5 * eps * eps - logp_const
            self.buf_val[t] = v
            self.buf_start[t] = torch.from_numpy(self._starts)
            a = act.numpy().clip(-1.0, 1.0)
            t1 = time.perf_counter()
            obs, rew, term, trunc, terminal = env.step_arrays(a)
            t2 = time.perf_counter()
            ended = term | trunc
            if expert is not None:
                expert.after_step(ended)
                te = time.perf_counter()
                timing["expert"] = timing.get("expert", 0.0) + te - t2
                t2 = te
            self._ep_ret += rew
            if ended.any():
                rows = np.flatnonzero(ended)
                envs = (rows[:, None] * n + np.arange(n)).reshape(-1)
                self.episode_returns.extend(self._ep_ret[envs].tolist())
                self._ep_ret[envs] = 0.0
                cut = trunc[rows]
                if cut.any():  # bootstrap the truncated episodes from their last observation
                    with torch.inference_mode():
                        v_end = self._value(torch.from_numpy(terminal[cut].reshape(-1, terminal.shape[-1])))
                    rew[(rows[cut][:, None] * n + np.arange(n)).reshape(-1)] += self.gamma * v_end.numpy()
            self.buf_rew[t] = torch.from_numpy(rew)
            self._starts = np.repeat(ended, n).astype(np.float32)
            self._obs = obs
            t3 = time.perf_counter()
            timing["inference"] += t1 - t0
            timing["env"] += t2 - t1
            timing["rollout"] += t3 - t2
            if on_step is not None:
                on_step(env.num_envs)
        t0 = time.perf_counter()
        with torch.inference_mode():
            last = self._value(torch.from_numpy(self._obs))
        timing["inference"] += time.perf_counter() - t0
        self.model.num_timesteps += self.n_steps * env.num_envs
        return last, torch.from_numpy(self._starts.copy())

    def advantages(self, last_values: torch.Tensor, last_dones: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE(lambda) advantages and returns (n_steps, num_envs), SB3's recursion."""
        adv = torch.zeros_like(self.buf_rew)
        gae = torch.zeros_like(last_values)
        g, gl = self.gamma, self.gamma * self.gae_lambda
        for t in reversed(range(self.n_steps)):
            if t == self.n_steps - 1:
                not_done, next_v = 1.0 - last_dones, last_values
            else:
                not_done, next_v = 1.0 - self.buf_start[t + 1], self.buf_val[t + 1]
            delta = self.buf_rew[t] + g * next_v * not_done - self.buf_val[t]
            gae = delta + gl * not_done * gae
            adv[t] = gae
        return adv, adv + self.buf_val

    # ---------------------------------------------------------------- update
    def minibatch_loss(self, obs: torch.Tensor, act: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
                       ret: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """PPO's loss on one minibatch (SB3's ``PPO.train``, term by term): ``(loss, policy loss,
        value loss, probability ratios)`` for observations (B, dim), unclipped actions, their
        log-probabilities at collection, advantages and returns (B,)."""
        clip, log_std = self.clip_range, self.policy.log_std.reshape(())
        mu, v = self._mean_and_value(obs)
        z = (act - mu) * torch.exp(-log_std)
        logp = -0.5 * z * z - log_std - _HALF_LOG_2PI
        if self.normalize_advantage and adv.numel() > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        ratio = torch.exp(logp - old_logp)
        policy_loss = -torch.min(adv * ratio, adv * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
        value_loss = torch.nn.functional.mse_loss(ret, v)
        # the Gaussian's entropy, the same for every state: 0.5 + 0.5 log(2 pi) + log_std
        entropy = 0.5 + _HALF_LOG_2PI + log_std
        return policy_loss - self.ent_coef * entropy + self.vf_coef * value_loss, policy_loss, value_loss, ratio

    def update(self, adv: torch.Tensor, ret: torch.Tensor) -> dict[str, float]:
        """``n_epochs`` passes of minibatch PPO updates; returns the last epoch's mean losses."""
        policy, clip = self.policy, self.clip_range
        policy.set_training_mode(True)
        opt = policy.optimizer
        total = self.n_steps * self.env.num_envs
        obs_all = self.buf_obs.reshape(total, -1)
        flat = torch.stack([self.buf_act.reshape(-1), self.buf_logp.reshape(-1), adv.reshape(-1), ret.reshape(-1)], 1)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "clip_fraction": 0.0}
        for _ in range(self.n_epochs):
            perm = torch.randperm(total, generator=self.gen)
            obs_p, flat_p = obs_all[perm], flat[perm]
            n_mb, sums = 0, [0.0, 0.0, 0.0]
            for s in range(0, total, self.batch_size):
                obs, (act, old_logp, a, r) = obs_p[s:s + self.batch_size], flat_p[s:s + self.batch_size].unbind(1)
                loss, policy_loss, value_loss, ratio = self.minibatch_loss(obs, act, old_logp, a, r)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm)
                opt.step()
                n_mb += 1
                with torch.no_grad():
                    sums[0] += float(policy_loss)
                    sums[1] += float(value_loss)
                    sums[2] += float(((ratio - 1).abs() > clip).float().mean())
            stats = {"policy_loss": sums[0] / n_mb, "value_loss": sums[1] / n_mb, "clip_fraction": sums[2] / n_mb}
        policy.set_training_mode(False)
        return stats

    # ---------------------------------------------------------------- the loop
    def learn(self, total_timesteps: int, on_step: Callable[[int], None] | None = None,
              on_rollout_end: Callable[[int, float | None], None] | None = None) -> None:
        """Rollouts and updates until ``model.num_timesteps`` has grown by ``total_timesteps``
        (rounded up to whole rollouts, as SB3). ``on_step(agent_steps)`` after every env step;
        ``on_rollout_end(num_timesteps, mean return of the last 100 episodes or None)`` after
        each rollout's collection, before its update (SB3's callback order)."""
        end = self.model.num_timesteps + int(total_timesteps)
        while self.model.num_timesteps < end:
            last_v, last_d = self.collect(on_step)
            t0 = time.perf_counter()
            adv, ret = self.advantages(last_v, last_d)
            t1 = time.perf_counter()
            self.timing["rollout"] += t1 - t0
            if on_rollout_end is not None:
                mean = float(np.mean(self.episode_returns)) if self.episode_returns else None
                on_rollout_end(int(self.model.num_timesteps), mean)
            t1 = time.perf_counter()
            self.update(adv, ret)
            self.timing["update"] += time.perf_counter() - t1
