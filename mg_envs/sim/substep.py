"""The automatic RK4 substep: from each grid's stiffness, checked on the grid itself.

Three steps, all at construction of the env (``max_substep_s="auto"``):

1. |lambda_max|, the fastest eigenvalue of the droop dynamics linearised at the flat start, by a
   dense central-difference Jacobian (:func:`fastest_eigenvalue`, grids on the dense network) or
   matrix-free with ARPACK on Jacobian-vector products of the sparse right-hand side
   (:func:`fastest_eigenvalue_sparse`, O(nnz) per product: no O(n^3) for 1000 inverters);
2. the substep bound :func:`substep_for`: h * |lambda_max| <= STIFFNESS_STEP, at most
   DEFAULT_MAX_SUBSTEP_S (the same at every voltage level: the accuracy asked for is per unit);
3. a probe (:func:`refine_substep`) that runs the grid with n_sub and 2 n_sub substeps and adds
   substeps when the Richardson error estimate exceeds PROBE_TOL_PU of V_ref.
"""

from __future__ import annotations

import math

import numpy as np

from mg_envs.sim.physics import DroopParams, droop_rhs, pack_params
from mg_envs.grids.presets import V_REF_PAPER_V
from mg_envs.grids.sparse_network import SparseNetwork
from mg_envs.validate import checked_substeps

#: Upper bound of the automatic RK4 substep (s).
DEFAULT_MAX_SUBSTEP_S = 0.005
#: The eigenvalue rule is ``min(DEFAULT_MAX_SUBSTEP_S, STIFFNESS_STEP / |lambda_max|)`` with
#: lambda_max the fastest eigenvalue of the linearised droop dynamics at the flat start. 0.07
#: keeps the error against a 1 ms reference below 1e-6 V on every shipped scenario and preset,
#: also under inputs that jump every step (docs/model.md, tests/test_physics.py): the paper
#: preset gets 4.3 ms (|lambda_max| = 15.6 1/s: 23 substeps of 0.1 s), the stressed one about
#: 2.9 ms (24.5 1/s: 35 substeps). Inputs redrawn at random every step are the worst case.
STIFFNESS_STEP = 0.07
#: The voltage level the two constants above were set on (the paper's V_ref, 169.7 V). RK4's
#: error scales with the voltage and with (h lambda)^4: in per unit of V_ref it does not depend
#: on the voltage level, so the rule is the same at every level and the probe's tolerance is per
#: unit (an absolute 1e-6 V would ask a 20 kV grid for 1e-6 / 20000 p.u. and triple its substeps).
VOLTAGE_SCALE_V = V_REF_PAPER_V
#: The eigenvalue rule is then checked on the grid itself: the first PROBE_STEPS control steps
#: of the scenario from its initial state, with full-scale random inputs redrawn every step, are
#: run with n_sub and 2 n_sub substeps; if the difference (x 16/15, RK4's Richardson estimate of
#: the error of the coarser run) exceeds PROBE_TOL_V, n_sub grows as (error / tol)^(1/4). The
#: paper's grid passes the probe with the eigenvalue rule's n_sub (3.5e-7 to 5.6e-7 V), so its
#: substeps are unchanged; lossy grids whose error per h*lambda is larger get more substeps.
PROBE_STEPS = 10
PROBE_TOL_V = 6.5e-7
#: The probe's tolerance per unit of the largest V_ref: PROBE_TOL_V at the paper's 169.7 V
#: (3.8e-9 p.u.), so the paper grid's substeps are those it always had.
PROBE_TOL_PU = PROBE_TOL_V / VOLTAGE_SCALE_V
#: A network change (an event, a trip or reconnection, a configuration drawn at reset) keeps a
#: row's n_sub while the new network's |lambda_max| is at most CHANGE_SLACK times the one n_sub
#: was sized for: RK4's error grows like (h lambda)^4, so within it the probe's 6.5e-7 V becomes at
#: most 1.1^4 x 6.5e-7 = 9.5e-7 V. A stiffer network gets ceil(n_sub lambda_new / lambda_sized)
#: substeps, the h lambda the construction chose (:func:`substeps_after_change`). The shipped
#: scenarios' events stay within it (at most 1.04 on the paper grid), so their substeps never change.
CHANGE_SLACK = 1.1
#: ARPACK's relative tolerance when a network change is checked (sparse networks): 10 % is the
#: question, so three digits are plenty and cost a fraction of the construction's 1e-6.
CHANGE_TOL = 1e-3

def substep_for(lam: float, v_ref_v: float) -> float:
    """The automatic RK4 substep (s) of a grid whose fastest eigenvalue is ``lam`` (1/s):
    ``min(DEFAULT_MAX_SUBSTEP_S, STIFFNESS_STEP / lam)``, whatever the voltage level ``v_ref_v``
    (V; the accuracy is per unit, :data:`VOLTAGE_SCALE_V`)."""
    return min(DEFAULT_MAX_SUBSTEP_S, STIFFNESS_STEP / max(lam, 1e-9))


def fastest_eigenvalue(g: np.ndarray, b: np.ndarray, params: DroopParams, phasor: bool) -> float:
    """|lambda|_max (1/s) of the droop dynamics linearised at the flat start (V = V_ref, theta = 0).

    A central-difference Jacobian of :func:`mg_envs.sim.physics.droop_rhs` in (theta, omega, V), its
    6 n perturbed states evaluated as one batch (:func:`fastest_eigenvalues` of one network).
    """
    return float(fastest_eigenvalues(g[None], b[None], params, phasor, central=True)[0])


def fastest_eigenvalues(g: np.ndarray, b: np.ndarray, params: DroopParams, phasor: bool,
                        central: bool = False) -> np.ndarray:
    """|lambda|_max (1/s) of k networks ``g``, ``b`` (k, n, n) at once, as (k,). One-sided
    differences (3 n + 1 states per network, relative error about 1e-6) unless ``central``."""
    return np.abs(np.linalg.eigvals(jacobians(g, b, params, phasor, central))).max(axis=1)


class StiffnessModel:
    """|lambda|_max (1/s) of many networks of one grid and preset, for the check of every network
    change (:attr:`mg_envs.sim.core.MicrogridCore.row_sub`).

    At the flat start P and Q are linear in the network's G and B, and so is the Jacobian of the
    droop dynamics: J(G, B) = J_0 + sum_ij (G_ij J^G_ij + B_ij J^B_ij). The 2 n^2 + 1 matrices
    are taken once from :func:`jacobians` (central differences of droop_rhs); a network's J is
    then one matrix-vector product, and only its eigenvalues remain to compute.

    Most changes do not need them either. In the eigenvector basis W of a reference network's
    Jacobian (the initial one), a new network's is W^-1 J W = diag(lambda_ref) + W^-1 (J - J_ref) W,
    similar to J, so Gershgorin's discs of it bound every eigenvalue of J: |lambda|_max <=
    max_i (|T_ii| + sum_j!=i |T_ij|), a product and a sum away. Where that bound is already small
    enough, it is the answer (an upper bound); elsewhere the eigenvalues are computed.
    """

    def __init__(self, n: int, params: DroopParams, phasor: bool, reference: tuple[np.ndarray, np.ndarray]):
        eye = np.eye(n * n).reshape(n * n, n, n)
        none = np.zeros((n * n, n, n))
        zero = np.zeros((1, n, n))
        jac = jacobians(np.concatenate([zero, eye, none]), np.concatenate([zero, none, eye]), params, phasor, True)
        self.n = n
        self.j0 = jac[0]
        self.slopes = (jac[1:] - jac[0]).reshape(2 * n * n, -1)  # (2 n^2, 9 n^2)
        self.y_ref = self._y(reference[0][None], reference[1][None])[0]
        lam, w = np.linalg.eig(self._jac(self.y_ref[None])[0])
        self.lam_ref = lam
        slopes = self.slopes.reshape(-1, 3 * n, 3 * n)
        # W^-1 S_k W for every slope S_k as two batched products, O(n^2 (3n)^3): an einsum of the three
        # operands at once loops over every index, O(n^2 (3n)^4) (20 s at 15 inverters)
        slopes_w = (np.linalg.inv(w) @ slopes @ w).reshape(2 * n * n, -1)
        # real and imaginary parts apart: two real products are twice as fast as one complex one
        self.slopes_w_re, self.slopes_w_im = np.ascontiguousarray(slopes_w.real), np.ascontiguousarray(slopes_w.imag)

    @staticmethod
    def _y(g: np.ndarray, b: np.ndarray) -> np.ndarray:
        k = g.shape[0]
        return np.concatenate([g.reshape(k, -1), b.reshape(k, -1)], axis=1)

    def _jac(self, y: np.ndarray) -> np.ndarray:
        n = self.n
        return self.j0 + (y @ self.slopes).reshape(y.shape[0], 3 * n, 3 * n)

    def __call__(self, g: np.ndarray, b: np.ndarray, enough: float = 0.0) -> np.ndarray:
        """|lambda|_max of the networks ``g``, ``b`` (k, n, n), as (k,); for a network whose
        Gershgorin bound is at most ``enough`` (1/s), that bound instead."""
        n = self.n
        y = self._y(g, b)
        dy = y - self.y_ref
        t_re, t_im = dy @ self.slopes_w_re, dy @ self.slopes_w_im
        t_re[:, ::3 * n + 1] += self.lam_ref.real  # the diagonal of each (3n, 3n) matrix
        t_im[:, ::3 * n + 1] += self.lam_ref.imag
        a = np.hypot(t_re, t_im).reshape(-1, 3 * n, 3 * n)
        bound = a.sum(axis=2).max(axis=1)  # |T_ii| + sum_j!=i |T_ij| >= |centre| + radius
        out = bound.copy()
        hard = np.flatnonzero(~(bound <= enough))
        if hard.size:
            out[hard] = np.abs(np.linalg.eigvals(self._jac(y[hard]))).max(axis=1)
        return out


def jacobians(g: np.ndarray, b: np.ndarray, params: DroopParams, phasor: bool, central: bool) -> np.ndarray:
    """(k, 3n, 3n) Jacobians in (theta, omega, V) of :func:`mg_envs.sim.physics.droop_rhs` at the flat
    start of the k networks ``g``, ``b`` (k, n, n), all perturbed states in one batch."""
    k, n = g.shape[0], g.shape[1]
    x0 = np.concatenate([np.zeros(n), np.zeros(n), np.asarray(params.v_ref_v, dtype=float)])
    steps = 1e-6 * np.maximum(1.0, np.abs(x0))
    # (6n, 3n): +e_k, then -e_k; one-sided: (3n + 1, 3n): +e_k, then x0
    x = np.concatenate([x0 + np.diag(steps), x0 - np.diag(steps) if central else x0[None]])
    m = x.shape[0]
    if k > 1:  # every network's perturbed states in one batch
        x = np.tile(x, (k, 1))
        g, b = np.repeat(g, m, axis=0), np.repeat(b, m, axis=0)
    th, om, v = x[:, :n], x[:, n:2 * n], x[:, 2 * n:]
    d = droop_rhs(np.cos(th), np.sin(th), om, v, np.zeros_like(v), g, b, params, phasor)
    # d(theta)/dt = omega in angle coordinates (the z form is the same ODE)
    f = np.concatenate([om if phasor else np.zeros_like(om), d[2], d[3]], axis=1).reshape(k, m, 3 * n)
    return ((f[:, :3 * n] - f[:, 3 * n:]) / ((2 if central else 1) * steps[:, None])).transpose(0, 2, 1)


def fastest_eigenvalue_sparse(net: SparseNetwork, params: DroopParams, phasor: bool, seed: int = 0,
                              tol: float = 1e-6) -> float:
    """|lambda|_max (1/s) of the same linearisation as :func:`fastest_eigenvalue`, matrix-free.

    The Jacobian is never formed: ARPACK (:func:`scipy.sparse.linalg.eigs`, largest magnitude)
    iterates on Jacobian-vector products, each a central difference of the sparse right-hand
    side (O(nnz) per product), so the cost grows like n, not n^3. ``tol`` is ARPACK's relative
    tolerance (the check of a network change asks for 1e-3, :data:`CHANGE_TOL`).
    """
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs

    from mg_envs.sim.sparse_kernels import evaluate

    n = net.n_inv
    par = pack_params(params)
    x0 = np.concatenate([np.zeros(n), np.zeros(n), np.asarray(params.v_ref_v, dtype=float)])
    scale = np.maximum(1.0, np.abs(x0))
    zeros = np.zeros((1, n))
    row = np.zeros(1, dtype=np.int64)
    out = np.empty((3, 1, n))
    p, q = np.empty((1, n)), np.empty((1, n))

    def rhs(x):
        th = x[:n]
        evaluate(np.cos(th)[None], np.sin(th)[None], x[None, n:2 * n].copy(), x[None, 2 * n:].copy(), zeros, row,
                 net.ints, net.vals, net.meta, net.n_int, par, phasor, p, q, out)
        return out.reshape(-1).copy()

    def matvec(d):
        d = np.real(np.asarray(d)).reshape(-1)
        size = np.abs(d / scale).max()
        if size == 0:
            return np.zeros(3 * n)
        step = 1e-6 / size
        return (rhs(x0 + step * d) - rhs(x0 - step * d)) / (2 * step)

    op = LinearOperator((3 * n, 3 * n), matvec=matvec, dtype=float)
    v0 = np.random.default_rng(seed).standard_normal(3 * n)
    try:
        vals = eigs(op, k=1, which="LM", v0=v0, tol=tol, maxiter=20 * 3 * n, return_eigenvectors=False)
    except ArpackNoConvergence as exc:  # pragma: no cover - ARPACK converges on these operators
        raise RuntimeError(
            f"the stiffness estimate did not converge ({exc}); pass max_substep_s=<seconds> to choose "
            "the RK4 substep yourself"
        ) from None
    return float(np.abs(vals).max())


def probe_voltages(core, n_sub: int, steps: int) -> np.ndarray:
    """V (steps, n_inv) of the probe run of ``core`` (a MicrogridCore) with ``n_sub`` substeps:
    a one-row copy of its grid, preset, physics and scenario, reset with seed 0, stepped with
    full-scale uniform random inputs from ``default_rng(0)``."""
    probe = type(core)(1, scenario=core.scenario, preset=core.preset, physics=core.physics, grid=core.grid,
                       max_cycles=steps, max_substep_s=core.dt / n_sub, backend=core.backend, network=core.network)
    probe.reset_row(0, seed=0)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (steps, 1, core.n_inv))
    if probe.vf:  # a scenario of the V+f task: the same probe, the frequency input held at zero
        actions = np.stack([actions, np.zeros_like(actions)], axis=-1)
    out = np.empty((steps, core.n_inv))
    for k in range(steps):
        probe.step(actions[k])
        out[k] = probe.v[0]
    return out


def refine_substep(core) -> tuple[int, float, float]:
    """(n_sub, max_substep_s, probe error in V) after the probe (see :data:`PROBE_TOL_PU`: its
    tolerance is PROBE_TOL_PU times the largest V_ref), starting from ``core.n_sub`` as the
    eigenvalue rule set it. Never fewer substeps."""
    steps = min(PROBE_STEPS, core.scenario.n_steps)
    n_sub = core.n_sub
    v_max = float(np.max(core.v_ref))
    tol = PROBE_TOL_V if v_max == VOLTAGE_SCALE_V else PROBE_TOL_PU * v_max
    for _ in range(4):
        # the check run takes 2 n_sub substeps: refuse a grid too stiff for it with the stiffness message
        checked_substeps(2 * n_sub, core.dt, getattr(core, "fastest_eigenvalue", None))
        err = float(np.abs(probe_voltages(core, n_sub, steps) - probe_voltages(core, 2 * n_sub, steps)).max()) * 16 / 15
        if not (math.isfinite(err) and err > tol):
            break
        n_sub = int(math.ceil(n_sub * (err / tol) ** 0.25 * 1.05))
    if n_sub == core.n_sub:
        return n_sub, core.max_substep_s, err
    return n_sub, core.dt / n_sub, err


def sized_stiffness(lam_initial: float, n_sub: int, dt_s: float, v_ref_v: float, auto: bool) -> float:
    """The |lambda_max| (1/s) that ``n_sub`` substeps per control step of ``dt_s`` are sized for.

    With the automatic substep it is ``lam_initial``, the eigenvalue of the initial network that
    the rule and the probe chose n_sub for. With a substep given by the user, the larger of
    ``lam_initial`` and what the eigenvalue rule allows for that substep (``STIFFNESS_STEP / h``;
    ``v_ref_v`` does not enter: the rule is per unit): a fine substep is not refined until the rule
    needs it.
    """
    if auto:
        return float(lam_initial)
    return max(float(lam_initial), STIFFNESS_STEP * n_sub / dt_s)


def substeps_after_change(n_sub: int, lam_new: float, lam_sized: float) -> int:
    """RK4 substeps per control step for a network whose |lambda_max| is ``lam_new`` (1/s), when
    ``n_sub`` substeps were sized for ``lam_sized`` (:data:`CHANGE_SLACK`). The result may exceed
    :data:`mg_envs.validate.MAX_SUBSTEPS`; the env then ends the episode instead of stepping."""
    if not math.isfinite(lam_new):
        return 2**62
    if lam_new <= CHANGE_SLACK * lam_sized:
        return int(n_sub)
    return int(math.ceil(n_sub * lam_new / lam_sized))
