"""Distributed-averaging proportional-integral (DAPI) secondary control of frequency and voltage.

After Simpson-Porco, Shafiee, Dörfler, Vasquez, Guerrero, Bullo, "Secondary frequency and voltage
control of islanded microgrids via distributed averaging", IEEE Trans. Ind. Electron. 62(11),
2015, written for the voltage-and-frequency task (:mod:`mg_envs.sim.vf_task`), in which
inverter i's droop is ``tau omega_dot = -omega - m (P - P_ref) + u_omega`` and
``tau V_dot = -V + V_ref + u_V - n (Q - Q_ref)``.

Frequency (the paper's DAPI): u_omega,i = Omega_i, the secondary variable, integrated as

    k_i Omega_dot_i = -omega_i - c sum_j a_ij (Omega_i - Omega_j)

with the neighbours' Omega_j received over the communication graph and Metropolis weights
a_ij = 1 / (1 + max(d_i, d_j)) (d the degrees; symmetric, as the paper's analysis assumes, and
the weighted Laplacian's eigenvalues lie in [0, 2] on every graph, so the discrete integration stays
stable whatever graph a communication change brings: with unit weights the star graph of
``comm_change`` on a 13-inverter grid, lambda_max = 13, made it oscillate). Summed over i the coupling
cancels, so an equilibrium has omega = 0 (frequency restored); then L Omega = 0, every Omega_i
is the same, and the droop's equilibrium gives m_i (P_i - P_ref,i) = Omega for all i:
proportional active-power sharing (m_i P_i equal when P_ref,i is proportional to 1 / m_i, as in
every shipped preset). Each inverter sends its Omega_i as its plan through the message endpoints
(:mod:`mg_envs.policy.messages`: the env's channel, with its graph, lost links, drops and delays),
with its degree for the weights, and uses the last values received from each neighbour.

Voltage (the paper's voltage DAPI, whose gain beta trades regulation against sharing):

    kappa_i e_dot_i = -beta_i (V_i - V_ref,i) - sum_j a_ij (n_i Q_i - n_j Q_j)

with u_V,i = e_i. The neighbour term is the observation's ``q_share_err`` (L (n Q))_i, measured
through the same channel. beta -> infinity regulates every voltage to V_ref (and gives up
reactive sharing); beta -> 0 shares exactly (n_i Q_i equal) and leaves the voltage level where
the droop puts it; in between, sum_i beta_i (V_i - V_ref,i) = 0 at equilibrium.

Tuning (as the paper does, by time-scale separation from the droop): the aggregate frequency
mode is tau k s^2 + k s + 1 = 0, critically damped at k = 4 tau = 0.4 s; k = 0.5 s (1 / k = 2 1/s)
leaves it slightly overdamped and restores the frequency within a few seconds; the coupling
c = 3 (``COUPLING``) makes the averaging as fast as the discrete integration allows with margin
(T_s c lambda_max / k <= 1.2 < 2). The voltage loop uses
1 / kappa = 0.5 1/s and beta = 4, the consensus baseline's gains (k_v = 2, k_q = 0.5,
:mod:`baselines.consensus`). Both integrators saturate at the input scale (anti-windup).
"""

from __future__ import annotations

import numpy as np

from mg_envs.policy import DistributedPolicy, PolicyContext

#: 1 / k_i (1/s): the frequency integrator's rate
OMEGA_RATE = 2.0
#: c, the gain of the averaging term on the Metropolis-weighted graph
COUPLING = 3.0
#: 1 / kappa_i (1/s) and beta_i of the voltage loop
VOLTAGE_RATE = 0.5
BETA = 4.0


def _gain(value, name: str, allow_zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name}={value!r}: expected a {'non-negative' if allow_zero else 'positive'} finite number")
    return float(value)


class DapiController:
    """One inverter's DAPI controller (frequency and voltage), see the module docstring."""

    def __init__(self, omega_rate: float = OMEGA_RATE, voltage_rate: float = VOLTAGE_RATE, beta: float = BETA):
        self.omega_rate = _gain(omega_rate, "omega_rate")
        self.voltage_rate = _gain(voltage_rate, "voltage_rate", allow_zero=True)
        self.beta = _gain(beta, "beta", allow_zero=True)
        self.n_failures = 0

    def reset(self, context: PolicyContext, index: int) -> None:
        if context.task != "voltage_frequency":
            raise ValueError(f"DAPI controls frequency and voltage: it needs task='voltage_frequency', "
                             f"got task={context.task!r}")
        self.index = index
        self.spec = context.obs_spec
        self.dt = context.control_period_s
        self.u_max = float(context.u_max_v[index])
        self.uw_max = float(context.u_omega_max_rad_s)
        self.omega_sec = 0.0  # Omega_i (rad/s)
        self.e = 0.0  # e_i = u_V,i (V)
        self.held: list[tuple[float, float]] = []  # the neighbours' (Omega_j, d_j) last received
        self.degree = 0.0
        self.n_failures = 0

    def _action(self) -> np.ndarray:
        return np.array([self.e / self.u_max, self.omega_sec / self.uw_max])

    def act(self, observation) -> np.ndarray:
        phys = self.spec.decode(observation, self.index)
        omega = float(phys["omega_dev"])
        dv = float(phys["v"] - self.spec.v_ref_v[self.index])
        self.degree = d = float(phys["degree"])
        coupling = sum((self.omega_sec - w) / (1.0 + max(d, dj)) for w, dj in self.held)
        d_omega = -omega - COUPLING * coupling
        d_e = -self.beta * dv - float(phys["q_share_err"])
        if not (np.isfinite(d_omega) and np.isfinite(d_e)):  # hold both inputs, count it
            self.n_failures += 1
            return self._action()
        self.omega_sec = float(np.clip(self.omega_sec + self.dt * self.omega_rate * d_omega, -self.uw_max, self.uw_max))
        self.e = float(np.clip(self.e + self.dt * self.voltage_rate * d_e, -self.u_max, self.u_max))
        return self._action()

    def plan(self) -> np.ndarray:
        """What this inverter sends its neighbours: its secondary variable Omega_i (rad/s) and its degree."""
        return np.array([self.omega_sec, self.degree])

    def refine(self, neighbour_plans) -> np.ndarray:
        """Keep the neighbours' (Omega_j, d_j) that arrived (used at the next step); the action stands."""
        self.held = [(float(p[0]), float(p[1])) for p in neighbour_plans]
        return self._action()


def dapi_policy(omega_rate: float = OMEGA_RATE, voltage_rate: float = VOLTAGE_RATE, beta: float = BETA,
                name: str = "dapi") -> DistributedPolicy:
    """DAPI frequency and voltage control, the secondary variables exchanged once per step."""
    DapiController(omega_rate, voltage_rate, beta)  # validate the gains once, up front
    return DistributedPolicy(name, lambda: DapiController(omega_rate, voltage_rate, beta), exchange_rounds=1)
