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

physical = normalised * scale (+ V_ref,i for the two voltages). An inverter without neighbours
sees its own voltage as the neighbour mean. Values are clipped to [-OBS_CLIP, OBS_CLIP].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

OBS_FIELDS = ("v_dev", "p", "q", "omega", "u_last", "v_nbr_dev", "consensus_err", "q_share_err", "degree")
OBS_UNITS = ("V", "W", "var", "rad/s", "V", "V", "V", "V", "1")
OBS_DIM = len(OBS_FIELDS)
OBS_CLIP = 100.0
P_SCALE_W = 1e4
Q_SCALE_VAR = 1e4
OMEGA_SCALE_RAD_S = 1.0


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
             self.u_max_v, v, v, v, np.full_like(v, max(1, self.n_inverters - 1))],
            axis=-1,
        )

    def decode(self, obs, agent_index: int | None = None) -> dict[str, np.ndarray]:
        """Physical quantities of observation(s): ``obs`` (..., OBS_DIM) of one agent or (n_inv, OBS_DIM).

        Returns a dict with keys ``v`` (V), ``p`` (W), ``q`` (var), ``omega`` (rad/s), ``u_last`` (V),
        ``v_nbr`` (V), ``consensus_err`` (V), ``q_share_err`` (V), ``degree``.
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
        }


def observe_numpy(v, p, q, omega, u, adjacency, lap, degree, n_v_per_var, v_ref_v, u_max_v) -> np.ndarray:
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
    np.nan_to_num(obs, copy=False, nan=0.0, posinf=OBS_CLIP, neginf=-OBS_CLIP)
    np.clip(obs, -OBS_CLIP, OBS_CLIP, out=obs)
    return obs.astype(np.float32)
