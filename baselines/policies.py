"""The reference controllers as named policies for ``mg-eval`` (entry-point group ``mg_envs.policies``).

pyproject.toml registers each factory below under its name (``droop = "baselines.policies:droop"``
...); ``mg-eval`` calls it with a :class:`mg_envs.evaluation.PolicyRequest` per run. The
controllers are imported inside the factories, so ``mg-eval list`` stays quick.

Koopman-DMPC, the central MPC and the NMPC are given ``--horizon`` only (None when not given):
every other setting, and the horizon when it is None, each controller reads from the
scenario's ``controller`` block in its ``PolicyContext`` at reset, by the function the Python
API uses too (:func:`baselines.mpc_settings.resolve_settings`), so ``mg-eval`` and
``koopman_dmpc_policy(...)`` run the same problem. The Koopman controllers use the shipped
models of the grid and preset; when those do not match the plant (another control period, or
``--physics paper``) models are fitted afresh, once per command (kept in ``request.shared``).
On a grid without shipped models the error names the command that writes them.
"""

from __future__ import annotations

from mg_envs.evaluation import EvaluationError, PolicyRequest, policy_factory

#: NMPC names: (solver, formulation) of baselines.nmpc.nmpc_policy.
NMPC_POLICIES = {"nmpc": ("auto", "offset-free"), "nmpc-paper": ("auto", "paper"), "nmpc-sqp": ("sqp", "offset-free"),
                 "nmpc-ipopt": ("ipopt", "offset-free"), "nmpc-slsqp": ("slsqp", "offset-free")}
#: Key of the fitted/loaded Koopman bundles in ``PolicyRequest.shared``.
MODELS_KEY = "baselines.koopman_bundles"


def koopman_bundle(request: PolicyRequest):
    """The Koopman bundle for the request's grid, preset, physics and control period.

    The shipped bundle when it matches the plant, else one fitted afresh (logged); kept in
    ``request.shared`` so a command fits each one once. EvaluationError on a grid other than the
    paper's without shipped models (naming ``python -m baselines.koopman``).
    """
    from baselines.koopman import PAPER_GRID, grid_identification_options, identify, load_bundle

    period = float(request.control_period_s)
    key = (request.grid, request.preset, request.physics, round(period, 12))
    cache = request.shared.setdefault(MODELS_KEY, {})
    if key in cache:
        return cache[key]
    grid = request.grid
    if grid is not None:
        from mg_envs.grids.grid_io import load_grid

        grid = load_grid(grid).name  # bundles are named by the grid's name, not its file
    try:
        bundle = load_bundle(request.preset, grid=grid)
    except FileNotFoundError as exc:
        if grid is not None and grid != PAPER_GRID:
            raise EvaluationError(" ".join(str(exc).split())) from None
        bundle = None
    except ValueError:
        bundle = None
    if bundle is None or bundle.physics != request.physics or abs(bundle.control_period_s - period) > 1e-12:
        shipped = "none" if bundle is None else f"{bundle.physics}, T_s = {bundle.control_period_s:g} s"
        request.log(f"fitting Koopman models for preset {request.preset}, physics {request.physics}, "
                    f"T_s = {period:g} s (shipped models: {shipped})")
        bundle = identify(request.preset, physics=request.physics, control_period_s=period,
                          **grid_identification_options(grid, period))
    cache[key] = bundle
    return bundle


@policy_factory("Q-V droop only: the primary control with no secondary input (u = 0)")
def droop(request: PolicyRequest):
    from baselines.droop import droop_policy

    return droop_policy()


@policy_factory("distributed averaging (consensus) secondary voltage control over the communication graph")
def consensus(request: PolicyRequest):
    from baselines.consensus import consensus_policy

    return consensus_policy()


@policy_factory("DAPI (distributed-averaging PI) frequency restoration with active-power sharing and its voltage "
                "counterpart (voltage-and-frequency task; the secondary variables exchanged through the env's channel)")
def dapi(request: PolicyRequest):
    from baselines.dapi import dapi_policy

    return dapi_policy()


@policy_factory("Koopman-DMPC, offset-free: one QP per inverter on its identified Koopman model", uses_horizon=True)
def koopman_dmpc(request: PolicyRequest):
    from baselines.koopman_dmpc import koopman_dmpc_policy

    return koopman_dmpc_policy(koopman_bundle(request), horizon=request.horizon, formulation="offset_free")


@policy_factory("Koopman-DMPC, offset-free, with one round of plan exchange among neighbours per step "
                "(through the env's channel)", uses_horizon=True)
def koopman_dmpc_exchange(request: PolicyRequest):
    from baselines.koopman_dmpc import EXCHANGE_ROUNDS, koopman_dmpc_policy

    return koopman_dmpc_policy(koopman_bundle(request), horizon=request.horizon, formulation="offset_free",
                               exchange_rounds=EXCHANGE_ROUNDS)


@policy_factory("Koopman-DMPC as the paper writes it (no offset-free correction)", uses_horizon=True)
def koopman_dmpc_paper(request: PolicyRequest):
    from baselines.koopman_dmpc import koopman_dmpc_policy

    return koopman_dmpc_policy(koopman_bundle(request), horizon=request.horizon, formulation="paper")


@policy_factory("centralised MPC: one QP over every inverter on the same Koopman models", uses_horizon=True)
def central_mpc(request: PolicyRequest):
    from baselines.central_mpc import central_mpc_policy

    return central_mpc_policy(koopman_bundle(request), horizon=request.horizon)


def _nmpc(name: str, description: str):
    solver, formulation = NMPC_POLICIES[name]

    @policy_factory(description, uses_horizon=True)
    def make(request: PolicyRequest):
        from baselines.nmpc import nmpc_policy

        # horizon None lets the NMPC take the scenario's controller block (H, Q, R, box)
        return nmpc_policy(solver=solver, formulation=formulation, horizon=request.horizon)

    make.__name__ = make.__qualname__ = name.replace("-", "_")
    return make


nmpc = _nmpc("nmpc", "nonlinear MPC on the droop model, offset-free (CasADi SQP if installed, else SciPy SLSQP)")
nmpc_paper = _nmpc("nmpc-paper", "nonlinear MPC as the paper writes it (CasADi SQP if installed, else SLSQP)")
nmpc_sqp = _nmpc("nmpc-sqp", "nonlinear MPC, offset-free, CasADi sqpmethod + qrqp (needs the nmpc extra)")
nmpc_ipopt = _nmpc("nmpc-ipopt", "nonlinear MPC, offset-free, CasADi IPOPT (needs the nmpc extra)")
nmpc_slsqp = _nmpc("nmpc-slsqp", "nonlinear MPC, offset-free, SciPy SLSQP")
