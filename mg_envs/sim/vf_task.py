"""The secondary voltage-and-frequency task: its inputs, extra observation fields and reward.

Beside the voltage task (the default, one input u_i per inverter), the ``"voltage_frequency"``
task gives every inverter a second input, the frequency set-point shift u_omega,i (rad/s),
which enters the frequency droop as u_i enters the voltage droop::

    tau_i omega_dot_i = -omega_i - m_i (P_i - P_ref,i) + u_omega,i
    tau_i v_dot_i     = -v_i + V_ref,i + u_i - n_i (Q_i - Q_ref,i)

Action per agent: (a_V, a_omega) in [-1, 1]^2; u_i = u_max,i a_V (u_max = 0.1 V_ref, the voltage
task's scale) and u_omega,i = u_omega,max a_omega with u_omega,max = ``u_omega_max_rad_s``
(default :data:`U_OMEGA_MAX_RAD_S`, 2 rad/s: the droop alone leaves 0.1 to 0.8 rad/s on the
shipped grids, which the input has to cancel).

Observation per agent: the voltage task's fields (:mod:`mg_envs.sim.observation`), then
:data:`VF_FIELDS`:

| index  | name           | physical quantity                                     | unit  | scale          |
|--------|----------------|-------------------------------------------------------|-------|----------------|
| D + 0  | u_omega_last   | u_omega,i applied during the last step                | rad/s | u_omega,max    |
| D + 1  | omega_dev      | omega_i (frequency deviation, finer scale)            | rad/s | 0.1 rad/s      |
| D + 2  | omega_nbr_dev  | mean omega of the communication neighbours            | rad/s | 0.1 rad/s      |
| D + 3  | p_share_err    | (L (m P))_i = sum_j a_ij (m_i P_i - m_j P_j)          | rad/s | 0.1 rad/s      |

D = OBS_DIM, the voltage task's length (10: its last field is ``alive``). The reactive-power sharing error against the neighbours,
(L (n Q))_i, is the voltage task's ``q_share_err``. An inverter without neighbours sees its own
frequency as the neighbour mean. Proportional active-power sharing means m_i P_i equal for all
i; the shipped presets set P_ref,i proportional to 1 / m_i, so it is the same as m_i (P_i - P_ref,i)
equal, which is what the frequency droop's equilibrium and DAPI share.

Reward per agent (:func:`vf_stage_cost`; weights :class:`VfWeights`, scenario data)::

    cost_i = w_freq (omega_i / 0.01)^2 + w_p_share ((L m P)_i / 0.01)^2
           + w_volt ((V_i - V_ref,i) / (0.01 V_ref,i))^2 + w_q_share ((L n Q)_i / (0.01 V_ref,i))^2
           + w_effort ((du_i / u_max,i)^2 + (du_omega,i / u_omega,max)^2)
    reward_i = -cost_i - band_penalty [V_i outside (1 +- band_frac) V_ref,i]

so a 0.01 rad/s frequency error, a 1 % voltage error or a 0.01 rad/s sharing error each cost
w (du: the change of the input over the step).

The task names and :class:`VfWeights` are scenario data (:mod:`mg_envs.scenarios.task`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mg_envs.scenarios.task import TASKS, VOLTAGE, VOLTAGE_FREQUENCY, VfWeights, check_task
from mg_envs.sim.observation import OBS_CLIP, OBS_DIM, OBS_FIELDS, ObservationSpec

#: Default scale of the frequency input: a_omega = 1 means u_omega = 2 rad/s.
U_OMEGA_MAX_RAD_S = 2.0
#: Physical units per normalised unit of the frequency fields of the observation.
FREQ_SCALE_RAD_S = 0.1
#: The extra observation fields of the V+f task, appended after the voltage task's.
VF_FIELDS = ("u_omega_last", "omega_dev", "omega_nbr_dev", "p_share_err")
VF_UNITS = ("rad/s", "rad/s", "rad/s", "rad/s")
VF_OBS_DIM = OBS_DIM + len(VF_FIELDS)
__all__ = ["TASKS", "VOLTAGE", "VOLTAGE_FREQUENCY", "VfWeights", "check_task", "VfObservationSpec", "vf_fields",
           "vf_stage_cost", "vf_reward", "neighbour_sums", "VF_FIELDS", "VF_OBS_DIM", "U_OMEGA_MAX_RAD_S"]
#: Normalisations of the cost terms: 0.01 rad/s, 1 % of V_ref.
COST_OMEGA_RAD_S = 0.01
COST_V_FRAC = 0.01


def check_u_omega_max(value) -> float:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value) and value > 0):
        raise ValueError(f"u_omega_max_rad_s={value!r}: expected a positive number of rad/s (the scale of a_omega)")
    return float(value)


@dataclass(frozen=True)
class VfObservationSpec(ObservationSpec):
    """:class:`ObservationSpec` of the V+f task: the voltage fields, then :data:`VF_FIELDS`."""

    u_omega_max_rad_s: float = U_OMEGA_MAX_RAD_S

    @property
    def fields(self) -> tuple[str, ...]:
        return OBS_FIELDS + VF_FIELDS

    @cached_property
    def _voltage_spec(self) -> ObservationSpec:
        return ObservationSpec(self.v_ref_v, self.u_max_v, self.n_inverters)

    def scales(self) -> np.ndarray:
        base = super().scales()
        extra = np.empty((base.shape[0], len(VF_FIELDS)))
        extra[:, 0] = self.u_omega_max_rad_s
        extra[:, 1:] = FREQ_SCALE_RAD_S
        return np.concatenate([base, extra], axis=1)

    def decode(self, obs, agent_index: int | None = None) -> dict[str, np.ndarray]:
        """The voltage task's quantities plus ``u_omega_last``, ``omega_dev``, ``omega_nbr``,
        ``p_share_err`` (rad/s)."""
        obs = np.asarray(obs, dtype=float)
        if obs.shape[-1] != VF_OBS_DIM:
            raise ValueError(f"expected observations with last dimension {VF_OBS_DIM} (the voltage-and-frequency "
                             f"task) but found shape {obs.shape}")
        out = self._voltage_spec.decode(obs[..., :OBS_DIM], agent_index)
        scales = self.scales()[:, OBS_DIM:]
        if agent_index is not None:
            scales = scales[agent_index]
        phys = obs[..., OBS_DIM:] * scales
        out.update(u_omega_last=phys[..., 0], omega_dev=phys[..., 1], omega_nbr=phys[..., 2],
                   p_share_err=phys[..., 3])
        return out


def neighbour_sums(x, adjacency, neighbour_lists=None) -> np.ndarray:
    """sum_j a_ij x_j per row and inverter, (n_envs, n_inv): by the adjacency (n_envs, n, n), or by
    neighbour lists (n_envs, n, max_degree) padded with -1 when their last axis is not empty."""
    if neighbour_lists is not None and neighbour_lists.shape[-1] > 0:
        rows = np.arange(x.shape[0])[:, None, None]
        vals = x[rows, np.maximum(neighbour_lists, 0)]  # (n_envs, n_inv, max_degree): O(edges), not O(n^2)
        return np.where(neighbour_lists >= 0, vals, 0.0).sum(axis=2)
    return np.einsum("bij,bj->bi", adjacency, x)


def vf_fields(u_omega, omega, p, m_rad_s_per_w, degree, nbr_omega_sum, nbr_mp_sum, u_omega_max) -> np.ndarray:
    """(n_envs, n_inv, len(VF_FIELDS)) float32: the extra fields from the state (n_envs, n_inv)
    arrays and the neighbour sums of omega and m P (:func:`neighbour_sums`); clipped as the
    voltage fields are."""
    mp = m_rad_s_per_w * p
    omega_nbr = np.where(degree > 0, nbr_omega_sum / np.maximum(degree, 1.0), omega)
    out = np.stack([u_omega / u_omega_max, omega / FREQ_SCALE_RAD_S, omega_nbr / FREQ_SCALE_RAD_S,
                    (degree * mp - nbr_mp_sum) / FREQ_SCALE_RAD_S], axis=-1)
    np.nan_to_num(out, copy=False, nan=0.0, posinf=OBS_CLIP, neginf=-OBS_CLIP)
    np.clip(out, -OBS_CLIP, OBS_CLIP, out=out)
    return out.astype(np.float32)


def vf_stage_cost(omega, p_share, v, v_ref, q_share, du, du_omega, u_max, u_omega_max, w: VfWeights):
    """The V+f stage cost per inverter (dimensionless), elementwise on (..., n_inv) arrays:
    ``p_share`` = (L m P)_i (rad/s), ``q_share`` = (L n Q)_i (V), ``du``, ``du_omega`` the input
    changes over the step (V, rad/s). One definition: the env's reward and the metrics' episode
    cost (:func:`mg_envs.policy.vf_metrics.vf_episode_cost`) both call it."""
    vs = COST_V_FRAC * v_ref
    return (w.w_freq * (omega / COST_OMEGA_RAD_S) ** 2 + w.w_p_share * (p_share / COST_OMEGA_RAD_S) ** 2
            + w.w_volt * ((v - v_ref) / vs) ** 2 + w.w_q_share * (q_share / vs) ** 2
            + w.w_effort * ((du / u_max) ** 2 + (du_omega / u_omega_max) ** 2))


def vf_reward(cost, v, v_ref, w: VfWeights):
    """-cost - band_penalty where |V - V_ref| > band_frac V_ref; non-finite -> -1e6 (as the voltage task)."""
    outside = np.abs(v - v_ref) > w.band_frac * v_ref
    rew = -cost - w.band_penalty * outside
    return np.where(np.isfinite(rew), rew, -1e6)
