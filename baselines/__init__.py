"""baselines: the reference controllers of mg-envs and the identification of their models.

One job: controllers and identification. Koopman-DMPC (:mod:`~baselines.koopman_dmpc`, its QP in
:mod:`~baselines.qp`, the batched form in :mod:`~baselines.batched_dmpc` and
:mod:`~baselines.batched_qp`), the EDMD/Koopman models it predicts with (:mod:`~baselines.edmd`,
:mod:`~baselines.observables`, :mod:`~baselines.koopman`, :mod:`~baselines.identification`), droop,
consensus, the centralised MPC and the NMPC (:mod:`~baselines.nmpc`, ``nmpc_casadi``,
``nmpc_slsqp``), registered as named policies for ``mg-eval`` (:mod:`~baselines.policies`).

The reports of ``mg-eval reproduce`` (the paper reproduction, every grid, faults) live in the
subpackage :mod:`baselines.reports`, which imports the controllers; no controller or
identification module imports it.

May import :mod:`mg_envs` (the policy protocol, the simulator for identification data, grids and
scenarios), numpy, scipy, osqp, numba and the optional casadi; never ``agents`` nor torch (checked by
``tests/test_layers.py``).
"""
