"""A trained actor as a :class:`mg_envs.policy.Policy`, in numpy only.

:class:`ActorPolicy` drives every inverter with one shared :class:`agents.numpy_actor.NumpyActor`
from that inverter's own observation (plus its one-hot id when the actor was trained with one):
the ids are folded into per-inverter first-layer biases at ``reset`` and one batched forward
pass serves the fleet. :class:`agents.sb3_policy.SB3Policy` is the same policy over a
stable-baselines3 model; :func:`load_actor_policy` builds one from a saved actor file (``.npz``,
:meth:`NumpyActor.save`), which needs neither torch nor stable-baselines3.

Observation fields: a checkpoint records the observation fields it was trained on
(``obs_fields`` in its metadata); the policy feeds its actor exactly those columns, selected by
name, so the env may append fields (``alive``, ...) without changing what an older actor sees. A
checkpoint without the record was trained on the nine base fields
(:data:`mg_envs.sim.observation.BASE_OBS_FIELDS`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from agents.numpy_actor import NumpyActor
from mg_envs.policy import PolicyContext
from mg_envs.sim.observation import BASE_OBS_FIELDS, field_indices


def checkpoint_fields(meta: dict, where: str) -> tuple[str, ...]:
    """The observation fields a checkpoint was trained on: its metadata's ``obs_fields`` (names of
    :data:`mg_envs.sim.observation.OBS_FIELDS`), or the nine base fields when it has none.
    ``where`` names the checkpoint in errors."""
    fields = meta.get("obs_fields")
    if fields is None:
        return BASE_OBS_FIELDS
    if not (isinstance(fields, list) and fields and all(isinstance(f, str) for f in fields)):
        raise ValueError(f"{where}: obs_fields={fields!r}; expected a list of observation field names")
    try:
        field_indices(fields)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return tuple(fields)


class ActorPolicy:
    """The shared actor for every inverter (deterministic actions).

    Args:
        actor: the actor (None only for a subclass that predicts otherwise).
        name: the policy's name in tables.
        agent_id: the actor was trained with a one-hot inverter id after each observation.
        obs_fields: the observation fields the actor was trained on, by name (default: the nine
            base fields); ``act`` selects them from each observation.

    Attributes:
        inference: ``"numpy"``.
        last_act_time_s: wall time of the last ``act`` for the whole fleet (s): one batched
            forward pass serves every inverter, so there is no per-inverter time.
    """

    inference = "numpy"
    unsupported_reason: str | None = None

    def __init__(self, actor: NumpyActor | None, name: str, agent_id: bool, obs_fields=BASE_OBS_FIELDS):
        self.actor = actor
        self.name = name
        self.agent_id = agent_id
        self.obs_fields = tuple(obs_fields)
        idx = field_indices(self.obs_fields)
        # the leading columns in order (every checkpoint so far): a slice, no gather per step
        self._cols = slice(0, idx.size) if np.array_equal(idx, np.arange(idx.size)) else idx
        self.last_act_time_s = np.nan

    def _input_size(self) -> int:
        return self.actor.obs_dim

    def _predict(self, obs: np.ndarray) -> np.ndarray:  # overridden where there is no numpy actor
        raise TypeError(f"{self.name}: no actor to evaluate")

    def reset(self, context: PolicyContext) -> None:
        self.agents = context.agents
        n = len(self.agents)
        k = len(self.obs_fields)
        expected = k + (n if self.agent_id else 0)
        got = self._input_size()
        if got != expected:
            raise ValueError(f"{self.name}: the checkpoint expects observations of size {got} but this env "
                             f"gives {expected} ({k} observation fields, {n} inverters"
                             f"{', with agent ids' if self.agent_id else ''})")
        self._eye = np.eye(n, dtype=np.float32)
        self._obs = np.empty((n, k), dtype=np.float32)
        self._forward = None
        if self.actor is not None:
            self._forward = self.actor.fixing_inputs(k, self._eye) if self.agent_id else self.actor
        self.last_act_time_s = np.nan

    def act(self, observations):
        t0 = time.perf_counter()
        obs, cols = self._obs, self._cols
        for i, agent in enumerate(self.agents):
            obs[i] = observations[agent][cols]
        if self._forward is not None:
            actions = self._forward(obs)
        else:
            full = np.concatenate([obs, self._eye], axis=1) if self.agent_id else obs
            actions = np.asarray(self._predict(full), dtype=np.float32).reshape(len(self.agents), 1)
        out = {a: actions[i] for i, a in enumerate(self.agents)}
        self.last_act_time_s = time.perf_counter() - t0
        return out


def load_actor_policy(path: "str | Path", name: str | None = None) -> ActorPolicy:
    """An :class:`ActorPolicy` from an actor file written by :meth:`NumpyActor.save` (numpy only).

    ``name`` defaults to the file's stem. The file's metadata says whether the actor takes the
    one-hot ids (``agent_id``, written by ``python -m agents.export_actors``; true when absent)
    and the observation fields it was trained on (``obs_fields``; the nine base fields when absent).
    """
    from agents.numpy_actor import ActorFileError

    path = Path(path)
    actor, meta = NumpyActor.load(path)
    agent_id = meta.get("agent_id", True)
    if not isinstance(agent_id, bool):
        raise ActorFileError(f"actor file {path}: agent_id={agent_id!r}; expected true or false")
    if actor.act_dim != 1:
        raise ActorFileError(f"actor file {path}: the actor has {actor.act_dim} outputs; expected 1 (one voltage "
                             "correction per inverter)")
    fields = checkpoint_fields(meta, f"actor file {path}")
    return ActorPolicy(actor, name or path.stem, agent_id, fields)
