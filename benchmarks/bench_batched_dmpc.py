"""Batched Koopman-DMPC against the per-inverter OSQP path: QP solvers, accuracy, throughput in the loop.

Three sections, printed as one JSON object (``--out FILE`` also writes it):

* ``qp_libraries``: the controller's own QPs (the condensed QP with the soft-box slack, recorded
  from closed-loop runs of the OSQP controller: load_step stressed, line_switch paper,
  comm_change stressed) at H_p = 3 and 10, ``free`` as the closed loop gives them and ``box``
  with the voltage bounds moved to nmpc_compare's 170-171 V so that they bind. Batch sizes 5,
  320 and 6400: each entry of a batch follows one inverter's recorded sequence, so warm starts
  see the next step's problem. Time per QP includes the Python that updates the batch through
  the solver's API (a loop of per-problem updates for proxsuite, one call per problem for daqp
  and quadprog; the stacked arrays that are the API of the two batched solvers are filled
  before the clock starts). Solvers: ``batched_gi`` (:class:`baselines.batched_qp.BatchedDenseQp`,
  warm-started from each problem's last active set), ``osqp`` (the controller's own
  ``CondensedMpcQp.solve_fast``, one problem per inverter, sequential), and where installed
  ``proxsuite`` (dense ``BatchQP`` + ``solve_in_parallel``), ``daqp``, ``quadprog`` (one call
  per QP), ``qpax`` (JAX, ``vmap`` + ``jit``). ``max_u_error_v``: worst |u_0 - u_0 of batched_gi|.
* ``accuracy``: max |action difference| between the batched policy and the per-inverter
  OSQP controllers, step by step along the OSQP policy's trajectory (paper scenarios at
  H_p = 3, both presets; nmpc_compare with its controller block, models fitted at T_s = 0.01 s;
  random_test rows).
* ``loop``: agent-steps per second with the policy in the loop (vector env step + policy), on
  the paper grid and on ``synthetic_feeder_100`` (``--agents`` agents per step), beside the
  vector env alone (random actions) and the per-inverter OSQP policy through the PettingZoo
  env, trial by trial in turn so that all see the same load. Two scenarios: ``load_step`` (the
  paper's on the paper grid; on the feeder the load step of ``bench_scale.py``, the scenario of
  the env's own throughput figures) and ``random_test`` (a new random scenario drawn at every
  autoreset, which the env alone pays for). Wall and process CPU time (all threads); the
  target is >= 2e5 agent-steps/s with the batched DMPC in the loop.

The feeder's Koopman models are not shipped: they are fitted once (minutes) and kept in
``--models-dir`` (default: a folder in the system's temp dir). Timings depend on the machine
and its load: the JSON records both. Run::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_batched_dmpc.py --out benchmarks/results_batched_dmpc.json
    PYTHONPATH=. python benchmarks/bench_batched_dmpc.py --quick          # a check of the wiring

The ``qp_libraries`` section lives in ``batched_dmpc_qp_libraries.py``; this file runs the other
two and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402

import mg_envs  # noqa: E402
from baselines.batched_dmpc import BatchedKoopmanDmpc  # noqa: E402
from baselines.koopman import (  # noqa: E402
    KoopmanBundle,
    bundle_filename,
    grid_identification_options,
    identify,
    load_bundle,
)
from baselines.koopman_dmpc import koopman_dmpc_policy  # noqa: E402
from mg_envs.grids.grid_io import load_grid  # noqa: E402
from mg_envs.microgrid_v0 import parallel_env  # noqa: E402
from mg_envs.policy import make_context  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_dmpc import load_average, machine_info  # noqa: E402  (the same machine record as the OSQP timing)
from bench_scale import scenario_for as scale_scenario  # noqa: E402  (the env benchmark's load step)
from batched_dmpc_qp_libraries import library_versions, qp_library_bench  # noqa: E402  (the qp_libraries section)

TARGET_AGENT_STEPS_PER_S = 2e5
FEEDER = "synthetic_feeder_100"


def log(msg: str) -> None:
    print(f"[bench_batched_dmpc {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- accuracy
def accuracy(quick: bool) -> dict:
    out = {}
    scenarios = [("load_step", "paper"), ("load_step", "stressed")] if quick else [
        (sc, preset) for sc in ("load_step", "line_switch", "comm_change") for preset in ("paper", "stressed")]
    for sc, preset in scenarios:
        out[f"{sc}/{preset}"] = _compare(sc, preset, load_bundle(preset), {"horizon": 3})
    if not quick:
        from mg_envs.scenarios import load_scenario

        block = dict(load_scenario("nmpc_compare").controller)
        for preset in ("paper", "stressed"):
            bundle = identify(preset, control_period_s=0.01)
            out[f"nmpc_compare/{preset}"] = _compare("nmpc_compare", preset, bundle, block)
    for seed in ((0,) if quick else (0, 1, 2, 3, 4)):
        out[f"random_test/paper/seed{seed}"] = _compare("random_test", "paper", load_bundle("paper"), {"horizon": 3},
                                                        seed=seed)
    log("accuracy: " + ", ".join(f"{k} {v['max_abs_action_diff']:.2g}" for k, v in out.items()))
    return out


def _compare(scenario, preset, bundle, block, seed=0) -> dict:
    settings = dict(block)
    horizon = int(settings.pop("horizon", 3))
    env = parallel_env(scenario=scenario, preset=preset)
    obs, _ = env.reset(seed=seed)
    reference = koopman_dmpc_policy(bundle, horizon=horizon, **settings)
    batched = BatchedKoopmanDmpc(bundle, horizon, **settings)
    reference.reset(make_context(env))
    batched.reset(make_context(env))
    worst, steps, active = 0.0, 0, 0
    while env.agents:
        a, b = reference.act(obs), batched.act(obs)
        worst = max(worst, max(abs(float(a[k][0]) - float(b[k][0])) for k in a))
        active += int((batched.last_iterations > 0).sum())
        obs, *_ = env.step(a)
        steps += 1
    return {"max_abs_action_diff": worst, "steps": steps, "horizon": horizon,
            "qps_with_active_bounds": active, "failures_batched": batched.total_failures,
            "failures_osqp": reference.n_failures}


# ----------------------------------------------------------------------------- throughput
def feeder_bundle(models_dir: Path) -> KoopmanBundle:
    grid = load_grid(FEEDER)
    try:
        return load_bundle(None, grid=FEEDER)
    except FileNotFoundError:
        pass
    path = models_dir / bundle_filename("paper", "paper+const", grid.name)
    if path.is_file():
        return load_bundle(str(path))
    log(f"fitting the Koopman models of {FEEDER} (once; kept in {path})")
    t0 = time.perf_counter()
    bundle = identify(None, **grid_identification_options(FEEDER))
    models_dir.mkdir(parents=True, exist_ok=True)
    bundle.save(path)
    log(f"fitted in {time.perf_counter() - t0:.0f} s")
    return bundle


def loop_scenario(grid: str | None, kind: str):
    """``"load_step"``: the paper's load step on the paper grid, the scale sweep's load step
    (bench_scale.py) elsewhere; ``"random_test"``: a new random scenario at every (auto)reset."""
    if kind == "random_test":
        return "random_test"
    return "load_step" if grid is None else scale_scenario(load_grid(grid))


def loop_bench(grid: str | None, scenario: str, bundle: KoopmanBundle, agents: int, steps: int, trials: int) -> dict:
    n_inv = len(bundle.models)
    rows = max(1, round(agents / n_inv))
    kw = {"scenario": loop_scenario(grid, scenario)} | ({} if grid is None else {"grid": grid})
    env = gym.make_vec(mg_envs.ENV_ID, num_envs=rows, **kw)
    plain = gym.make_vec(mg_envs.ENV_ID, num_envs=rows, **kw)
    obs, _ = env.reset(seed=0)
    plain.reset(seed=0)
    policy = BatchedKoopmanDmpc(bundle, 3)
    t0 = time.perf_counter()
    policy.reset(make_context(env.unwrapped), n_envs=rows)
    setup_s = time.perf_counter() - t0
    random_actions = np.random.default_rng(0).uniform(-1, 1, (8, rows, n_inv)).astype(np.float32)
    state = {"obs": obs, "ended": np.zeros(rows, dtype=bool), "k": 0}

    def dmpc_trial():
        t_policy = 0.0
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(steps):
            t1 = time.perf_counter()
            a = policy.act_batch(state["obs"])
            t_policy += time.perf_counter() - t1
            state["obs"], _, term, trunc, _ = env.step(a)
            policy.reset_rows(state["ended"])
            state["ended"] = term | trunc
        return time.perf_counter() - t0, time.process_time() - c0, t_policy

    def env_trial():
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(steps):
            state["k"] += 1
            plain.step(random_actions[state["k"] % 8])
        return time.perf_counter() - t0, time.process_time() - c0

    dmpc_trial()  # warm-up (compiles on a first run)
    env_trial()
    d_runs, e_runs = [], []
    for _ in range(trials):
        d_runs.append(dmpc_trial())
        e_runs.append(env_trial())
    agent_steps = rows * n_inv * steps
    wall = float(np.median([r[0] for r in d_runs]))
    out = {
        "grid": load_grid(grid).name, "scenario": scenario, "n_inverters": n_inv, "num_envs": rows,
        "agents_per_step": rows * n_inv,
        "steps_per_trial": steps, "trials": trials, "policy_setup_s": round(setup_s, 3),
        "dmpc_loop_agent_steps_per_s": agent_steps / wall,
        "dmpc_loop_agent_steps_per_cpu_s": agent_steps / float(np.median([r[1] for r in d_runs])),
        "policy_us_per_agent_step": 1e6 * float(np.median([r[2] for r in d_runs])) / agent_steps,
        "env_alone_agent_steps_per_s": agent_steps / float(np.median([r[0] for r in e_runs])),
        "env_alone_agent_steps_per_cpu_s": agent_steps / float(np.median([r[1] for r in e_runs])),
        "solver_failures": policy.total_failures,
        "qps_with_active_bounds_last_step": int((policy.last_iterations > 0).sum()),
    }
    out.update(osqp_loop(kw, bundle, trials))
    out["speedup_over_osqp_loop"] = out["dmpc_loop_agent_steps_per_s"] / out["osqp_loop_agent_steps_per_s"]
    out["target_met"] = out["dmpc_loop_agent_steps_per_s"] >= TARGET_AGENT_STEPS_PER_S
    log(f"{out['grid']} {scenario}: batched DMPC in the loop {out['dmpc_loop_agent_steps_per_s']:.3g} agent-steps/s "
        f"(env alone {out['env_alone_agent_steps_per_s']:.3g}, OSQP loop {out['osqp_loop_agent_steps_per_s']:.3g})")
    return out


def osqp_loop(env_kw: dict, bundle, trials) -> dict:
    """The per-inverter OSQP policy through the PettingZoo env: one episode per trial."""
    walls, cpus, n = [], [], 0
    for trial in range(max(1, trials)):
        env = parallel_env(**env_kw)
        obs, _ = env.reset(seed=trial)
        policy = koopman_dmpc_policy(bundle, horizon=3)
        policy.reset(make_context(env))
        steps = 0
        c0, t0 = time.process_time(), time.perf_counter()
        while env.agents:
            obs, *_ = env.step(policy.act(obs))
            steps += 1
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        n = steps * len(bundle.models)
    return {"osqp_loop_agent_steps_per_s": n / float(np.median(walls)),
            "osqp_loop_agent_steps_per_cpu_s": n / float(np.median(cpus)), "osqp_loop_agent_steps_per_trial": n}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes, steps and scenarios: a check of the wiring")
    parser.add_argument("--agents", type=int, default=6400, help="agents per vector step in the loop (default 6400)")
    parser.add_argument("--steps", type=int, default=200, help="vector steps per loop trial (default 200: two episodes)")
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--skip", action="append", default=[], choices=["qp_libraries", "accuracy", "loop"])
    parser.add_argument("--models-dir", type=Path, default=Path(tempfile.gettempdir()) / "mg_envs_koopman_models")
    parser.add_argument("--out", type=Path, help="also write the JSON to this file")
    args = parser.parse_args(argv)
    steps, trials = (20, 1) if args.quick else (args.steps, args.trials)
    load_before, t0 = load_average(), time.perf_counter()
    out: dict = {"benchmark": "batched_koopman_dmpc", "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                 "quick": args.quick, "numba_threads": numba.get_num_threads(),
                 "target_agent_steps_per_s": TARGET_AGENT_STEPS_PER_S}
    if "qp_libraries" not in args.skip:
        out["qp_libraries"] = [qp_library_bench(h, args.quick, log) for h in (3, 10)]
    if "accuracy" not in args.skip:
        out["accuracy"] = accuracy(args.quick)
    if "loop" not in args.skip:
        bundles = {None: load_bundle("paper"), FEEDER: feeder_bundle(args.models_dir)}
        loops = [loop_bench(grid, scenario, bundle, args.agents, steps, trials)
                 for scenario in ("load_step", "random_test") for grid, bundle in bundles.items()]
        out["loop"] = loops
        out["target_met"] = {scenario: all(r["target_met"] for r in loops if r["scenario"] == scenario)
                             for scenario in ("load_step", "random_test")}
    out.update({"machine": {**machine_info(), **library_versions()}, "load_average_before": load_before, "load_average_after": load_average(),
                "wall_time_s": round(time.perf_counter() - t0, 1)})
    text = json.dumps(out, indent=1, default=float)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
