"""The kernel sections of the environment benchmark (``bench_envs.py``): the RK4 kernel against
the vector env's step, the per-call breakdown of one step, and the RK4 accuracy per substep.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from benchmarks.envs_timing import ENV_ID, ratio, round_robin_ns, round_robin_samples


def kernel_state(n: int):
    from mg_envs.sim.core import MicrogridCore

    core = MicrogridCore(n)
    core.reset_rows(np.arange(n), list(range(n)))  # row r seeded with r
    return core


def kernel_name(n: int) -> str:
    """Which numba kernel mg_envs.sim.physics.rk4_step_into runs for n rows (as shipped)."""
    from mg_envs.sim import physics

    if n < physics.BLOCK_MIN_ROWS:
        return "rows"
    return "blocks_parallel" if n >= physics.PARALLEL_MIN_ROWS else "blocks"


def _with_parallel_min_rows(fn, parallel_min_rows: int | None):
    """``fn`` with mg_envs.sim.physics.PARALLEL_MIN_ROWS overridden during the call (None: as shipped)."""
    if parallel_min_rows is None:
        return fn
    from mg_envs.sim import physics

    def call():
        saved = physics.PARALLEL_MIN_ROWS
        physics.PARALLEL_MIN_ROWS = parallel_min_rows
        try:
            fn()
        finally:
            physics.PARALLEL_MIN_ROWS = saved

    return call


def rk4_call(c, parallel_min_rows: int | None = None, n_sub: int | None = None):
    """A no-argument call of the public mg_envs.sim.physics.rk4_step on core ``c``'s state.

    rk4_step returns new arrays: it copies the state, packs the parameters and (for 32 rows or
    more) lays the admittances out for the SIMD kernel on every call; the env does not use it.
    ``parallel_min_rows`` overrides mg_envs.sim.physics.PARALLEL_MIN_ROWS during the call to force
    the serial (a huge value) or the parallel (1) block kernel; None keeps the shipped threshold.
    """
    from mg_envs.sim import physics

    def call():
        physics.rk4_step(c.zr, c.zi, c.omega, c.v, c.u, c.g, c.b, c.params, c.dt, n_sub or c.n_sub,
                         c.phasor, "auto")

    return _with_parallel_min_rows(call, parallel_min_rows)


def rk4_into_call(c, parallel_min_rows: int | None = None, n_sub: int | None = None):
    """A no-argument call of mg_envs.sim.physics.rk4_step_into exactly as ``MicrogridCore.step`` makes it.

    In place on core ``c``'s state (each call advances it by one control period with the core's
    held input ``c.u``), with the packed parameters ``c._par`` and the SIMD-layout admittances
    ``c.g_t``, ``c.b_t``; P and Q go into ``c.p``, ``c.q``. ``parallel_min_rows`` as in
    :func:`rk4_call`. Below mg_envs.sim.physics.BLOCK_MIN_ROWS rows the row kernel runs whatever the
    threshold, so forcing serial or parallel changes nothing there.
    """
    from mg_envs.sim import physics

    def call():
        physics.rk4_step_into(c.zr, c.zi, c.omega, c.v, c.u, c.g, c.b, c._par, c.dt, n_sub or c.n_sub,
                              c.phasor, c.p, c.q, c.g_t, c.b_t)

    return _with_parallel_min_rows(call, parallel_min_rows)


def endless_vector_env(n: int, seed: int):
    """(env, step): a vector env that never truncates and a no-argument step of it (no autoreset)."""
    env = gym.make_vec(ENV_ID, num_envs=n, max_cycles=10**9)
    env.reset(seed=seed)
    acts = np.random.default_rng(seed).uniform(-1, 1, (8, n, 5)).astype(np.float32)
    k = [0]

    def step():
        k[0] += 1
        env.step(acts[k[0] % 8])

    return env, step


def endless_vector_step(n: int, seed: int):
    """A no-argument step of a vector env that never truncates (no autoreset in the timing)."""
    return endless_vector_env(n, seed)[1]


KERNEL_CALLS = ("rk4_step_into", "rk4_step_into_serial", "rk4_step_into_parallel",
                "rk4_step", "rk4_step_serial", "rk4_step_parallel")


def bench_kernel(n: int, reps: int, seed: int) -> dict:
    """The RK4 at n rows (default substeps) and the vector env's step, interleaved round-robin so that
    the env overhead is a same-load difference.

    ``rk4_step_into*``: the in-place call that MicrogridCore.step makes (as shipped / forced serial /
    forced parallel); the env overhead and the kernel share are relative to it. ``rk4_step*``: the
    public copying entry point mg_envs.sim.physics.rk4_step, for comparison.
    """
    from mg_envs.sim import physics

    c = kernel_state(n)
    fns = {"rk4_step_into": rk4_into_call(c), "rk4_step_into_serial": rk4_into_call(c, 1 << 62),
           "rk4_step_into_parallel": rk4_into_call(c, 1),
           "rk4_step": rk4_call(c), "rk4_step_serial": rk4_call(c, 1 << 62), "rk4_step_parallel": rk4_call(c, 1),
           "vector_step": endless_vector_step(n, seed)}
    samples = round_robin_samples(fns, reps)
    med = {name: float(np.median(v)) for name, v in samples.items()}
    out = {"num_envs": n, "rk4_substeps": c.n_sub, "parallel_min_rows": physics.PARALLEL_MIN_ROWS,
           "block_min_rows": physics.BLOCK_MIN_ROWS,
           "rk4_step_uses": "parallel" if n >= physics.PARALLEL_MIN_ROWS else "serial",
           "kernel": kernel_name(n), "forcing_applies": n >= physics.BLOCK_MIN_ROWS, "reps": reps}
    for name in KERNEL_CALLS:
        out[f"{name}_ms"] = round(med[name] / 1e6, 4)
        out[f"{name}_us_per_row"] = round(med[name] / 1e3 / n, 3)
        out[f"{name}_min_ms"] = round(float(samples[name].min()) / 1e6, 4)
    out["rk4_step_into_agent_steps_per_s"] = round(n * c.n_inv / (med["rk4_step_into"] / 1e9), 1)
    out["rk4_step_agent_steps_per_s"] = round(n * c.n_inv / (med["rk4_step"] / 1e9), 1)
    out["rk4_step_copy_overhead_ms"] = round((med["rk4_step"] - med["rk4_step_into"]) / 1e6, 4)
    out["vector_step_no_reset_ms"] = round(med["vector_step"] / 1e6, 4)
    out["vector_step_no_reset_min_ms"] = round(float(samples["vector_step"].min()) / 1e6, 4)
    out["env_overhead_ms"] = round((med["vector_step"] - med["rk4_step_into"]) / 1e6, 4)
    out["kernel_share_of_vector_step"] = ratio(med["rk4_step_into"], med["vector_step"])
    return out


# ---------------------------------------------------------------------------------- breakdown
BREAKDOWN_PARTS = ("rk4_step_into", "post_step_numba", "check_actions", "rest_of_core_step", "face_own_work")


def bench_breakdown(n: int, reps: int, seed: int) -> dict:
    """Median time of the calls one step makes, interleaved round-robin, at n rows.

    Times the faces' step (envs that never truncate, so no reset is in the figure), core.step, and
    the parts of core.step's numba path: ``rk4_step_into`` (the in-place RK4, see
    :func:`rk4_into_call`), ``post_step_numba`` (``MicrogridCore._post_step_numba``: the fused
    observation / reward / failure kernel and its output arrays) and ``check_actions``; plus the
    face's info builder (``infos``: ``agent_infos`` for PettingZoo, ``row_info`` for Gymnasium, the
    vector env's ``_info``). Residuals: ``rest_of_core_step`` = core.step minus its timed parts
    (conversion and clipping of the actions, the event lookup, u_prev / u, the done flags and
    failure reasons); ``face_own_work`` = face step minus core.step (action conversion, reading the
    cached observation, infos, rewards and the dicts; for the vector env also the autoreset check
    and the reward sum). ``observations_cached`` is ``core.observations()`` after a step: it only
    returns the kernel's array, and its time is inside ``face_own_work``.
    """
    from mg_envs.envs.faces import agent_infos, row_info
    from mg_envs.microgrid_v0 import parallel_env

    c = kernel_state(n)
    c.max_cycles = 10**9
    acts = np.random.default_rng(seed).uniform(-1, 1, (16, n, c.n_inv))
    k = [0]

    def core_step():
        k[0] += 1
        c.step(acts[k[0] % 16])

    core_step()  # so that observations() returns the step's cached array
    fns = {}
    if n == 1:
        pz = parallel_env(max_cycles=10**9)
        pz.reset(seed=seed)
        dicts = [{a: acts[j, 0, i:i + 1].astype(np.float32) for i, a in enumerate(pz.possible_agents)} for j in range(16)]
        gy = gym.make(ENV_ID, max_cycles=10**9).unwrapped
        gy.reset(seed=seed)
        f32 = acts[:, 0].astype(np.float32)
        no_clip = np.zeros(c.n_inv, dtype=bool)
        fns["pettingzoo_step"] = lambda: pz.step(dicts[k[0] % 16])
        fns["gymnasium_unwrapped_step"] = lambda: gy.step(f32[k[0] % 16])
        fns["pettingzoo_infos"] = lambda: agent_infos(pz.core, 0, (), no_clip)
        fns["gymnasium_unwrapped_infos"] = lambda: row_info(gy.core, 0, (), no_clip)
    else:
        venv, vstep = endless_vector_env(n, seed)
        no_clip = np.zeros((n, c.n_inv), dtype=bool)
        fns["vector_step"] = vstep
        fns["vector_infos"] = lambda: venv.unwrapped._info({}, no_clip)
    fns |= {
        "core_step": core_step,
        "rk4_step_into": rk4_into_call(c),
        "post_step_numba": c._post_step_numba,
        "check_actions": lambda: c.check_actions(acts[0]),
        "observations_cached": c.observations,
    }
    t = {name: v / 1e3 for name, v in round_robin_ns(fns, reps).items()}
    t["rest_of_core_step"] = t["core_step"] - t["rk4_step_into"] - t["post_step_numba"] - t["check_actions"]
    out = {"num_envs": n, "reps": reps, "median_us": {name: round(v, 2) for name, v in t.items()}}
    for face in ("pettingzoo_step", "gymnasium_unwrapped_step", "vector_step"):
        if face in t:
            own = t[face] - t["core_step"]
            infos = t[face.replace("_step", "_infos")]
            share = {p: ratio(t[p], t[face]) for p in BREAKDOWN_PARTS[:-1]} | {"face_own_work": ratio(own, t[face])}
            out[face] = {"face_own_work_us": round(own, 2), "infos_us": round(infos, 2),
                         "share": share | {"infos": ratio(infos, t[face])}}
    return out


def bench_rk4_accuracy(quick: bool, seed: int) -> dict:
    """Max |V - V_1ms| over the first 6 s against a 1 ms RK4 reference, per substep setting and
    preset (the flat-start transient and the 5 s event included), with the kernel cost per row.

    Settings: the env's default (``max_substep_s`` as MicrogridCore's signature gives it) and
    fixed 2.5 / 5 / 10 ms. Actions: zero, a fixed vector, and redrawn uniformly every step. The
    cost is the forced-serial block kernel at 256 rows, through the env's in-place call
    (``rk4_step_into``) and through the public copying ``rk4_step``.
    """
    import inspect

    from mg_envs.sim.core import MicrogridCore

    default = inspect.signature(MicrogridCore.__init__).parameters["max_substep_s"].default
    scenarios = ["load_step"] if quick else ["load_step", "line_switch", "comm_change", "nmpc_compare", "random_train"]
    presets = ["paper", "stressed"]
    settings = [default] + [h for h in (0.0025, 0.005, 0.01) if h != default]
    fixed = np.array([[0.5, -0.3, 0.8, 1.0, -1.0]])
    redrawn = np.random.default_rng(seed).uniform(-1, 1, (600, 1, 5))
    patterns = {"zero": lambda k: np.zeros((1, 5)), "fixed": lambda k: fixed, "redrawn_every_step": lambda k: redrawn[k]}

    def trajectory(scenario, preset, h, action):
        core = MicrogridCore(1, scenario=scenario, preset=preset, max_substep_s=h)
        core.reset_row(0, seed=1234)
        steps = min(core.max_cycles, int(round(6.0 / core.dt)))
        out = np.empty((steps, core.n_inv))
        for k in range(steps):
            core.step(action(k))
            out[k] = core.v[0]
        return out, core.dt / core.n_sub

    refs = {(s, p, a): trajectory(s, p, 0.001, f)[0] for s in scenarios for p in presets for a, f in patterns.items()}
    rows, n_subs = [], set()
    for h in settings:
        row = {"max_substep_s": h, "is_default": h == default, "by_preset": {}}
        for preset in presets:
            worst = {a: (0.0, None) for a in patterns}
            by_scenario = {a: {} for a in patterns}
            used = set()
            for (s, p, a), ref in refs.items():
                if p == preset:
                    got, h_used = trajectory(s, p, h, patterns[a])
                    used.add(round(h_used, 6))
                    err = float(np.abs(got - ref).max())
                    by_scenario[a][s] = float(f"{err:.3g}")
                    if err > worst[a][0]:
                        worst[a] = (err, s)
            n_sub = MicrogridCore(1, preset=preset, max_substep_s=h).n_sub  # at T_s = 0.1 s (load_step)
            n_subs.add(n_sub)
            row["by_preset"][preset] = {"substeps_used_s": sorted(used), "substeps_per_0.1s_step": n_sub} | {
                f"max_err_v_{a}": worst[a][0] for a in patterns} | {f"worst_scenario_{a}": worst[a][1] for a in patterns} | {
                "err_v_by_action_and_scenario": by_scenario}
        rows.append(row)
    c = kernel_state(256)
    cost = round_robin_ns({(kind, n): call(c, 1 << 62, n) for n in sorted(n_subs)
                           for kind, call in (("rk4_step", rk4_call), ("rk4_step_into", rk4_into_call))}, 40)
    for row in rows:
        for d in row["by_preset"].values():
            for kind in ("rk4_step", "rk4_step_into"):
                d[f"{kind}_serial_us_per_row_256_rows"] = round(cost[kind, d["substeps_per_0.1s_step"]] / 1e3 / 256, 3)
    return {"reference_substep_s": 0.001, "horizon_s": 6.0, "scenarios": scenarios, "presets": presets,
            "action_patterns": list(patterns), "settings": rows}
