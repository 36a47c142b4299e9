"""The droop laws of one inverter, written once for every evaluator of the model.

Elementwise arithmetic only, so the same two functions serve numpy arrays (the reference in
:mod:`mg_envs.sim.physics`), CasADi columns (the NMPC's prediction model, through
:func:`mg_envs.sim.physics.voltage_rate`) and scalars inside the numba kernels
(:mod:`mg_envs.sim.kernels`, :mod:`mg_envs.sim.sparse_kernels`, which compile them, as they do the
stage cost, into helpers that LLVM inlines into every kernel). The operation order is fixed
here, so every evaluator computes the same rounding.
"""


def voltage_law(v, v_ref, u, n, q, q_ref, tau):
    """dv/dt (V/s) from tau v_dot = -v + V_ref + u - n (Q - Q_ref)."""
    return (-v + v_ref + u - n * (q - q_ref)) / tau


def frequency_law(omega, m, p, p_ref, tau):
    """d(omega)/dt (rad/s^2) from tau omega_dot = -omega - m (P - P_ref)."""
    return (-omega - m * (p - p_ref)) / tau


def frequency_input_law(omega, m, p, p_ref, tau, u_omega):
    """d(omega)/dt (rad/s^2) from tau omega_dot = -omega - m (P - P_ref) + u_omega: the frequency
    droop of the voltage-and-frequency task, whose secondary input u_omega (rad/s) enters the
    frequency droop as u enters the voltage droop. With u_omega = 0 it equals
    :func:`frequency_law` (x + 0.0 is x), so the two tasks' trajectories agree bit for bit then."""
    return (-omega - m * (p - p_ref) + u_omega) / tau
