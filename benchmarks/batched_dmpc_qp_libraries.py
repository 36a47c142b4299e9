"""The ``qp_libraries`` section of ``bench_batched_dmpc.py``: the batched solver against other QP libraries.

The controller's own condensed QPs are recorded from closed-loop runs of the OSQP controller
(:func:`record_qps`) and solved in batches by :class:`baselines.batched_qp.BatchedDenseQp`, by the
controller's own OSQP path and, where installed, by proxsuite, daqp, quadprog and qpax
(:func:`qp_library_bench`; the module docstring of ``bench_batched_dmpc.py`` says what is timed).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numba
import numpy as np

from baselines.batched_dmpc_kernel import condensed_qp_terms
from baselines.batched_qp import BatchedDenseQp
from baselines.koopman_dmpc import koopman_dmpc_policy
from baselines.qp import CondensedMpcQp
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import make_context

BATCH_SIZES = (5, 320, 6400)
BOX_V = (170.0, 171.0)  # nmpc_compare's box

def record_qps(horizon: int, n_steps: int) -> list[list[tuple]]:
    """Per (scenario, inverter): the sequence of (qp, d, P, A, q, l, u) the OSQP controller solved."""
    sequences: dict[tuple, list] = {}
    original = CondensedMpcQp.solve_fast
    key = [None]  # the scenario being run

    def spy(self, psi0, v_ref, u_prev, offset=0.0, offset_n=0.0, u_target=0.0):
        t = condensed_qp_terms(self)
        d = np.array([*psi0, offset, offset_n, v_ref, u_prev, u_target, 1.0])
        h = self.horizon
        q = np.concatenate([t.map_q @ d, np.full(h, t.q_slack)])
        lo = np.concatenate([np.full(h, t.u_min), t.map_l @ d, np.full(h, -np.inf), np.zeros(h)])
        hi = np.concatenate([np.full(h, t.u_max), np.full(h, np.inf), t.map_u @ d, np.full(h, np.inf)])
        sequences.setdefault((key[0], id(self)), []).append(
            ((psi0, v_ref, u_prev, offset, offset_n), t.p, t.a, q, lo, hi, self))
        return original(self, psi0, v_ref, u_prev, offset, offset_n, u_target)

    CondensedMpcQp.solve_fast = spy
    try:
        for scenario, preset in (("load_step", "stressed"), ("line_switch", "paper"), ("comm_change", "stressed")):
            key[0] = scenario
            env = parallel_env(scenario=scenario, preset=preset, max_cycles=n_steps)
            obs, _ = env.reset(seed=0)
            policy = koopman_dmpc_policy(preset=preset, horizon=horizon)
            policy.reset(make_context(env))
            while env.agents:
                obs, *_ = env.step(policy.act(obs))
    finally:
        CondensedMpcQp.solve_fast = original
    return list(sequences.values())


def with_box(lo: np.ndarray, hi: np.ndarray, h: int, v_ref: float, v_min: float, v_max: float):
    """Bounds of the same QP with the soft box moved to BOX_V (the rows hold v_min/max - v_free)."""
    lo, hi = lo.copy(), hi.copy()
    lo[h : 2 * h] += BOX_V[0] - v_min
    hi[2 * h : 3 * h] += BOX_V[1] - v_max
    return lo, hi


def qp_library_bench(horizon: int, quick: bool, log: Callable[[str], None] = lambda msg: None) -> dict:
    seqs = record_qps(horizon, 30 if quick else 100)
    n_t = min(len(s) for s in seqs)
    out = {"horizon": horizon, "n_vars": 2 * horizon, "n_constraint_rows": 4 * horizon,
           "recorded_sequences": len(seqs), "steps_per_sequence": n_t}
    h = horizon
    for variant in ("free", "box"):
        # instance (j, t): sequence j % n_seq at step t; the QP's P and A are its kind
        insts = []
        for s in seqs:
            qp = s[0][6]
            rows = []
            for args, P, A, q, lo, hi, _ in s[:n_t]:
                if variant == "box":
                    lo, hi = with_box(lo, hi, h, args[1], qp.v_min, qp.v_max)
                rows.append((P, A, q, lo, hi))
            insts.append(rows)
        res = {}
        for size in BATCH_SIZES[:2] if quick else BATCH_SIZES:
            steps = 3 if size >= 6400 else 6
            seq_of = np.arange(size) % len(insts)
            shift = np.arange(size) // len(insts)
            batch = [[insts[seq_of[j]][(t + shift[j]) % n_t] for j in range(size)] for t in range(steps + 1)]
            res[str(size)] = solvers_on(batch, h)
            log(f"H_p={h} {variant} batch {size}: " + ", ".join(
                f"{k} {v['us_per_qp']:.3g} us" for k, v in res[str(size)].items() if "us_per_qp" in v))
        out[variant] = res
    out["osqp_controller_us_per_qp"] = osqp_controller_time(seqs, n_t)
    return out


def solvers_on(batch: list[list[tuple]], h: int) -> dict:
    """Each solver over the steps of ``batch`` (step 0 is a warm-up); us per QP, worst u_0 error."""
    size, n = len(batch[0]), 2 * h
    out = {}
    # ours: kinds = distinct (P, A) objects
    solver = BatchedDenseQp(n, 4 * h)
    kind_of: dict[int, int] = {}
    kinds = np.empty((len(batch), size), dtype=np.int64)
    for t, step in enumerate(batch):
        for j, (P, A, *_rest) in enumerate(step):
            k = kind_of.get(id(P))
            if k is None:
                k = kind_of[id(P)] = solver.add_kind(P, A)
            kinds[t, j] = k
    times, ref = [], []
    for t, step in enumerate(batch):
        q, lo, hi = (np.array([e[c] for e in step]) for c in (2, 3, 4))  # its API: arrays, filled by the caller
        t0 = time.perf_counter()
        sol = solver.solve(kinds[t], q, lo, hi)
        times.append(time.perf_counter() - t0)
        ref.append(sol.x[:, 0])
    out["batched_gi"] = {"us_per_qp": 1e6 * float(np.median(times[1:])) / size,
                         "failures": int((~sol.ok).sum()), "max_iterations": int(sol.iterations.max())}
    for name, run in (("proxsuite", _proxsuite), ("daqp", _daqp), ("quadprog", _quadprog), ("qpax", _qpax)):
        try:
            t_per, u0 = run(batch, h)
        except ImportError as exc:
            out[name] = {"skipped": f"not installed ({exc.name or exc})"}
            continue
        err = max(float(np.nanmax(np.abs(u0[t] - ref[t]))) for t in range(len(batch)))
        out[name] = {"us_per_qp": 1e6 * t_per / size, "max_u_error_v": err}
    return out


def _proxsuite(batch, h):
    from proxsuite import proxqp

    n, m = 2 * h, 4 * h
    qps = proxqp.dense.BatchQP()
    for P, A, q, lo, hi in batch[0]:
        qp = qps.init_qp_in_place(n, 0, m)
        qp.settings.eps_abs, qp.settings.eps_rel = 1e-9, 0.0
        qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        qp.init(P, q, None, None, A, np.maximum(lo, -1e20), np.minimum(hi, 1e20))
    handles = [qps.get(j) for j in range(len(batch[0]))]  # after every insert: the vector does not move again
    proxqp.dense.solve_in_parallel(qps, numba.get_num_threads())
    times, u0 = [], [np.array([hd.results.x[0] for hd in handles])]
    hessian = [id(e[0]) for e in batch[0]]
    for step in batch[1:]:
        t0 = time.perf_counter()
        for j, (hd, (P, A, q, lo, hi)) in enumerate(zip(handles, step)):
            if id(P) != hessian[j]:  # the inverter's degree changed: a new Hessian
                hessian[j] = id(P)
                hd.update(H=P, g=q, l=np.maximum(lo, -1e20), u=np.minimum(hi, 1e20))
            else:
                hd.update(g=q, l=np.maximum(lo, -1e20), u=np.minimum(hi, 1e20))
        proxqp.dense.solve_in_parallel(qps, numba.get_num_threads())
        times.append(time.perf_counter() - t0)
        u0.append(np.array([hd.results.x[0] for hd in handles]))
    return float(np.median(times)), u0


def _daqp(batch, h):
    from ctypes import c_int

    import daqp

    sense = np.zeros(4 * h, dtype=c_int)
    times, u0 = [], []
    for step in batch:
        t0 = time.perf_counter()
        xs = [daqp.solve(P, q, A, np.minimum(hi, 1e30), np.maximum(lo, -1e30), sense)[0] for P, A, q, lo, hi in step]
        times.append(time.perf_counter() - t0)
        u0.append(np.array([x[0] for x in xs]))
    return float(np.median(times[1:])), u0


def _quadprog(batch, h):
    import quadprog

    # C' x >= b over the finite sides: u >= u_min, -u >= -u_max, V + s >= lo, -(V - s) >= -hi, s >= 0
    times, u0, prepared = [], [], {}
    for step in batch:
        t0 = time.perf_counter()
        xs = []
        for P, A, q, lo, hi in step:
            if id(P) not in prepared:
                C = np.vstack([A[:h], -A[:h], A[h : 2 * h], -A[2 * h : 3 * h], A[3 * h :]]).T.copy()
                prepared[id(P)] = (P.copy(), C)
            G, C = prepared[id(P)]
            b = np.concatenate([lo[:h], -hi[:h], lo[h : 2 * h], -hi[2 * h : 3 * h], lo[3 * h :]])
            xs.append(quadprog.solve_qp(G, -q, C, b, 0)[0])
        times.append(time.perf_counter() - t0)
        u0.append(np.array([x[0] for x in xs]))
    return float(np.median(times[1:])), u0


def _qpax(batch, h):
    import jax
    import jax.numpy as jnp
    import qpax

    jax.config.update("jax_enable_x64", True)
    n = 2 * h
    solve = jax.jit(jax.vmap(lambda P, q, G, g: qpax.solve_qp(P, q, jnp.zeros((0, n)), jnp.zeros(0), G, g,
                                                               solver_tol=1e-8)[0]))
    times, u0 = [], []
    for step in batch:
        P, A, q, lo, hi = (np.array([e[c] for e in step]) for c in range(5))
        G = np.concatenate([-A[:, :h], A[:, :h], -A[:, h : 2 * h], A[:, 2 * h : 3 * h], -A[:, 3 * h :]], axis=1)
        g = np.concatenate([-lo[:, :h], hi[:, :h], -lo[:, h : 2 * h], hi[:, 2 * h : 3 * h], -lo[:, 3 * h :]], axis=1)
        t0 = time.perf_counter()
        x = np.asarray(solve(P, q, G, g))
        times.append(time.perf_counter() - t0)
        u0.append(x[:, 0])
    return float(np.median(times[1:])), u0


def osqp_controller_time(seqs, n_t: int) -> float:
    """The controller's own OSQP call (solve_fast, warm-started along each recorded sequence), us per QP."""
    total, count = 0.0, 0
    for s in seqs:
        qp = s[0][6]
        for args, *_ in s[:n_t]:
            t0 = time.perf_counter()
            qp.solve_fast(*args)
            total += time.perf_counter() - t0
            count += 1
    return 1e6 * total / count


def library_versions() -> dict:
    from importlib import metadata

    versions = {"numba": numba.__version__}
    for name in ("proxsuite", "daqp", "quadprog", "qpax", "jax"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions
