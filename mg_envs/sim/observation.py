"""The per-agent observation: one float32 vector of named, normalised fields.

| index | name            | physical quantity                                  | unit  | scale           |
|-------|-----------------|----------------------------------------------------|-------|-----------------|
| 0     | v_dev           | V_i - V_ref,i                                      | V     | 0.05 V_ref,i    |
| 1     | p               | P_i                                                | W     | 10 kW           |
| 2     | q               | Q_i                                                | var   | 10 kvar         |
| 3     | omega           | omega_i (frequency deviation)                      | rad/s | 1 rad/s         |
| 4     | u_last          | u_i applied during the last step                   | V     | u_max,i         |
| 5     | v_nbr_dev       | mean voltage of the neighbours - V_ref,i           | V     | 0.05 V_ref,i    |
| 6     | consensus_err   | (L V)_i = sum_j a_ij (V_i - V_j)                   | V     | 0.05 V_ref,i    |
| 7     | q_share_err     | (L (n * Q))_i, zero when Q is shared as n_i Q_i    | V     | 0.05 V_ref,i    |
| 8     | degree          | number of communication neighbours                 | 1     | N - 1           |
| 9     | alive           | 1 while the inverter is connected, 0 while tripped | 1     | 1               |
| 10    | loading         | |S_i| / S_n,i, the loading against the rating    | 1     | 1               |

physical = normalised * scale (+ V_ref,i for the two voltages). An inverter without neighbours
sees its own voltage as the neighbour mean. Values are clipped to [-OBS_CLIP, OBS_CLIP].

Fields are addressed by name (:data:`OBS_FIELDS`, :func:`field_indices`), never by a number
typed elsewhere: new fields are appended at the end, so the leading ones keep their index and
their values. :data:`BASE_OBS_FIELDS` are the nine fields of the first release (``alive`` and
``loading`` came later; ``loading`` is 0 for a preset without ratings); a policy trained on them reads those columns by name (``agents`` checkpoints record the
fields they were trained on).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mg_envs.errors import did_you_mean

#: The nine fields of the first release, in their order (a checkpoint without a record of its
#: fields was trained on these).
BASE_OBS_FIELDS = ("v_dev", "p", "q", "omega", "u_last", "v_nbr_dev", "consensus_err", "q_share_err", "degree")
#: Every field of the observation, in order: the base fields, then the appended ones.
OBS_FIELDS = BASE_OBS_FIELDS + ("alive", "loading")
OBS_UNITS = ("V", "W", "var", "rad/s", "V", "V", "V", "V", "1", "1", "1")
OBS_DIM = len(OBS_FIELDS)
#: The index of ``alive`` (1.0 connected, 0.0 tripped; the post-step kernel writes it).
ALIVE = OBS_FIELDS.index("alive")
#: The index of ``loading`` (|S| / S_n; written after the post-step kernel, :func:`loading_column`).
LOADING = OBS_FIELDS.index("loading")
OBS_CLIP = 100.0
P_SCALE_W = 1e4
Q_SCALE_VAR = 1e4
OMEGA_SCALE_RAD_S = 1.0


def field_indices(fields) -> np.ndarray:
    """The column of each name in ``fields`` (a sequence of :data:`OBS_FIELDS` names), int64.

    Raises ValueError naming an unknown or repeated field (with a "did you mean").
    """
    if isinstance(fields, str) or not hasattr(fields, "__iter__"):
        raise ValueError(f"observation fields {fields!r}: expected a sequence of names from {OBS_FIELDS}")
    names = list(fields)
    for name in names:
        if name not in OBS_FIELDS:
            raise ValueError(f"observation field {name!r}{did_you_mean(str(name), OBS_FIELDS)}; "
                             f"expected names from {OBS_FIELDS}")
    if len(set(names)) != len(names):
        raise ValueError(f"observation fields {names}: a field is repeated; expected each at most once")
    return np.array([OBS_FIELDS.index(name) for name in names], dtype=np.int64)


def select_fields(obs: np.ndarray, fields) -> np.ndarray:
    """The columns ``fields`` (names) of observations ``obs`` (..., OBS_DIM): a view when they are
    the leading columns in order (the base fields of an older policy), else a copy."""
    idx = field_indices(fields)
    if np.array_equal(idx, np.arange(idx.size)):
        return obs[..., :idx.size]
    return obs[..., idx]


@dataclass(frozen=True)
class ObservationSpec:
    """Scales of the observation fields for one grid and preset; decodes vectors."""

    v_ref_v: np.ndarray  # (n_inv,)
    u_max_v: np.ndarray  # (n_inv,)
    n_inverters: int

    @property
    def fields(self) -> tuple[str, ...]:
        return OBS_FIELDS

    def scales(self) -> np.ndarray:
        """(n_inv, OBS_DIM) physical units per normalised unit."""
        return self._scales

    @cached_property
    def _scales(self) -> np.ndarray:
        v = 0.05 * self.v_ref_v
        return np.stack(
            [v, np.full_like(v, P_SCALE_W), np.full_like(v, Q_SCALE_VAR), np.full_like(v, OMEGA_SCALE_RAD_S),
             self.u_max_v, v, v, v, np.full_like(v, max(1, self.n_inverters - 1)), np.ones_like(v), np.ones_like(v)],
            axis=-1,
        )

    def decode(self, obs, agent_index: int | None = None) -> dict[str, np.ndarray]:
        """Physical quantities of observation(s): ``obs`` (..., OBS_DIM) of one agent or (n_inv, OBS_DIM).

        Returns a dict with keys ``v`` (V), ``p`` (W), ``q`` (var), ``omega`` (rad/s), ``u_last`` (V),
        ``v_nbr`` (V), ``consensus_err`` (V), ``q_share_err`` (V), ``degree``, ``alive`` (bool),
        ``loading`` (|S| / S_n).
        """
        obs = np.asarray(obs, dtype=float)
        if obs.shape[-1] != OBS_DIM:
            raise ValueError(f"expected observations with last dimension {OBS_DIM} but found shape {obs.shape}")
        scales = self.scales()
        v_ref = self.v_ref_v
        if agent_index is not None:
            scales = scales[agent_index]
            v_ref = v_ref[agent_index]
        phys = obs * scales
        return {
            "v": phys[..., 0] + v_ref,
            "p": phys[..., 1],
            "q": phys[..., 2],
            "omega": phys[..., 3],
            "u_last": phys[..., 4],
            "v_nbr": phys[..., 5] + v_ref,
            "consensus_err": phys[..., 6],
            "q_share_err": phys[..., 7],
            "degree": np.rint(phys[..., 8]),
            "alive": phys[..., ALIVE] > 0.5,
            "loading": phys[..., LOADING],
        }


def loading_column(p, q, s_rated_va) -> np.ndarray:
    """The ``loading`` field, |S| / S_n clipped to [0, OBS_CLIP] (0 where non-finite, or for an
    unrated preset: ``s_rated_va`` None); ``p``, ``q`` (n_envs, n_inv) in W and var."""
    if s_rated_va is None:
        return np.zeros(np.shape(p))
    out = np.hypot(p, q) / s_rated_va
    return np.clip(np.nan_to_num(out, nan=0.0, posinf=OBS_CLIP), 0.0, OBS_CLIP)


def observe_numpy(v, p, q, omega, u, adjacency, lap, degree, n_v_per_var, v_ref_v, u_max_v,
                  s_rated_va=None) -> np.ndarray:
    """(n_envs, n_inv, OBS_DIM) float32 observations of the true state, in numpy.

    The reference of the post-step kernel (:func:`mg_envs.sim.kernels.post_step`, which the env
    runs; the tests compare the two) and the observation of ``backend="numpy"``. State arrays
    (n_envs, n_inv) in V, W, var, rad/s and V; ``adjacency``, ``lap`` (n_envs, n_inv, n_inv) the
    communication graph in force and its Laplacian; ``degree`` (n_envs, n_inv); the parameters
    (n_inv,).
    """
    vs = 0.05 * v_ref_v
    nbr_sum = np.einsum("bij,bj->bi", adjacency, v)
    v_nbr = np.where(degree > 0, nbr_sum / np.maximum(degree, 1.0), v)
    lv = degree * v - nbr_sum
    nq = n_v_per_var * q
    qs = np.einsum("bij,bj->bi", lap, nq)
    n_envs, n_inv = v.shape
    obs = np.empty((n_envs, n_inv, OBS_DIM))
    obs[..., 0] = (v - v_ref_v) / vs
    obs[..., 1] = p / P_SCALE_W
    obs[..., 2] = q / Q_SCALE_VAR
    obs[..., 3] = omega / OMEGA_SCALE_RAD_S
    obs[..., 4] = u / u_max_v
    obs[..., 5] = (v_nbr - v_ref_v) / vs
    obs[..., 6] = lv / vs
    obs[..., 7] = qs / vs
    obs[..., 8] = degree / max(1, n_inv - 1)
    obs[..., ALIVE] = 1.0  # a tripped inverter exists only with faults (mg_envs.sim.fault_channel)
    obs[..., LOADING] = loading_column(p, q, s_rated_va)
    np.nan_to_num(obs, copy=False, nan=0.0, posinf=OBS_CLIP, neginf=-OBS_CLIP)
    np.clip(obs, -OBS_CLIP, OBS_CLIP, out=obs)
    return obs.astype(np.float32)
