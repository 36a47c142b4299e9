#!/usr/bin/env python
"""The voltage-and-frequency task on every shipped grid: droop, consensus and DAPI, and DAPI's trade-off curve.

Run from the repository root::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_vf.py --out benchmarks/results_vf.json
    PYTHONPATH=. python benchmarks/bench_vf.py --quick --no-figures --out /tmp/results_vf.json   # a smoke test
    PYTHONPATH=. python benchmarks/bench_vf.py --docs-from benchmarks/results_vf.json  # the block only

For every shipped grid it rolls out, under ``task="voltage_frequency"``, droop alone, the
consensus voltage baseline (a voltage-task controller: a_omega = 0, the frequency left to the
droop) and DAPI (:mod:`baselines.dapi`) on ``load_step``, ``line_switch``, ``comm_change`` and
``faults/trip`` (seed 0), and on ``--seeds`` episodes of ``random_test`` (seeds 0, 1, ...; mean and
the half-width of the 95 % confidence interval, Student's t). The metrics are those of
:func:`mg_envs.policy.vf_metrics.compute_vf_metrics`, the cost the V+f reward's (minus the summed
reward), the controller time the fleet's ``act`` per step (median; under the machine's load at
the time, which the JSON records).

The trade-off curve sweeps DAPI's voltage gain beta (:data:`BETAS`; the voltage integrator's rate
scaled as ``TRADEOFF_RATE / (1 + beta)`` so that both the sharing loop and the regulation loop stay
stable at T_s = 0.1 s) on ``load_step`` run for ``TRADEOFF_STEPS`` steps (the steady state), and
plots the voltage-regulation error (RMS of V - V_ref over the last second, % of V_ref) against the
reactive-sharing error (the spread of n_i Q_i over its mean, last second), one figure per grid
(``docs/figures/vf_tradeoff_<grid>.png``), with droop's and consensus' points. The ``vf-results``
and ``vf-tradeoff`` blocks of docs/voltage-frequency.md are written from the JSON by
``benchmarks/update_docs.py``. Benchmarks print numbers; they never assert.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

FIGURES = ROOT / "docs" / "figures"
SCENARIOS = ("load_step", "line_switch", "comm_change", "faults/trip")
CONTROLLERS = ("droop", "consensus", "dapi")
BETAS = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
TRADEOFF_RATE = 10.0
TRADEOFF_STEPS = 300
#: the metrics of a run kept in the JSON (units in mg_envs.policy.metrics.VF_METRIC_UNITS)
KEEP = ("failed", "freq_restoration_time_max_s", "freq_final_max_dev_rad_s", "p_sharing_err_final_rel",
        "q_sharing_err_final_rel", "v_max_dev_pct", "v_final_rms_dev_pct", "v_final_max_dev_pct")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def make_policy(name: str, beta: float | None = None):
    if name == "droop":
        from baselines.droop import droop_policy

        return droop_policy()
    if name == "consensus":
        from baselines.consensus import consensus_policy

        return consensus_policy()
    from baselines.dapi import dapi_policy

    if beta is None:
        return dapi_policy()
    return dapi_policy(beta=beta, voltage_rate=TRADEOFF_RATE / (1.0 + beta), name=f"dapi(beta={beta:g})")


def run_one(policy, grid, scenario: str, seed: int, max_cycles: int | None = None) -> dict:
    from mg_envs.envs.pettingzoo_env import parallel_env
    from mg_envs.policy import rollout

    env = parallel_env(grid=grid, scenario=scenario, task="voltage_frequency", max_cycles=max_cycles)
    tr = rollout(policy, env=env, seed=seed)
    m = tr.vf_metrics()
    out = {k: m[k] for k in KEEP}
    nadir = [x for x in m["freq_nadir_rad_s"] if math.isfinite(x)]
    out["freq_nadir_rad_s"] = min(nadir) if nadir else math.nan
    out["cost"] = float(-tr.rewards.sum())
    out["act_time_median_s"] = float(np.median(tr.act_time_fleet_s))
    out["failure"] = tr.failure
    return out


def ci95(values) -> dict:
    """Mean and 95 % half-width (Student's t) over the finite values; ``n`` of ``n_total`` were finite
    (a restoration time is infinite in an episode that never restores its frequency)."""
    values = list(values)
    x = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    out = {"mean": math.nan, "half_width": math.nan, "n": int(x.size), "n_total": len(values)}
    if x.size == 1:
        out["mean"] = float(x[0])
    elif x.size > 1:
        from scipy.stats import t

        out["mean"] = float(x.mean())
        out["half_width"] = float(t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return out


def run(seeds: int, quick: bool) -> dict:
    from mg_envs.grids.grid_io import shipped_grids

    t0 = time.time()
    load0 = os.getloadavg()
    grids = shipped_grids()
    betas = BETAS[::3] if quick else BETAS
    res = {"generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "nproc": os.cpu_count(),
           "load_average_start": list(load0), "quick": quick, "seeds": seeds, "betas": list(betas),
           "tradeoff_rate": TRADEOFF_RATE, "tradeoff_steps": TRADEOFF_STEPS, "grids": {}}
    for name in grids:
        grid = None if name == "ieee14_paper" else name
        g = res["grids"][name] = {"fixed": {}, "random_test": {}, "tradeoff": {}}
        for sc in SCENARIOS[:1] if quick else SCENARIOS:
            g["fixed"][sc] = {c: run_one(make_policy(c), grid, sc, 0) for c in CONTROLLERS}
            log(f"{name} {sc}: " + ", ".join(
                f"{c} restore {r['freq_restoration_time_max_s']:.3g} s, P {100 * r['p_sharing_err_final_rel']:.3g} %"
                for c, r in g["fixed"][sc].items()))
        for c in CONTROLLERS:
            runs = [run_one(make_policy(c), grid, "random_test", s) for s in range(seeds)]
            g["random_test"][c] = {k: ci95([r[k] for r in runs]) for k in KEEP[1:] + ("freq_nadir_rad_s", "cost")}
            g["random_test"][c]["failed"] = int(sum(r["failed"] for r in runs))
        log(f"{name} random_test ({seeds} seeds) done")
        g["tradeoff"]["dapi"] = [
            {"beta": b, **run_one(make_policy("dapi", b), grid, "load_step", 0, TRADEOFF_STEPS)} for b in betas]
        g["tradeoff"]["droop"] = run_one(make_policy("droop"), grid, "load_step", 0, TRADEOFF_STEPS)
        g["tradeoff"]["consensus"] = run_one(make_policy("consensus"), grid, "load_step", 0, TRADEOFF_STEPS)
        log(f"{name} trade-off done")
    res["load_average_end"] = list(os.getloadavg())
    res["wall_s"] = time.time() - t0
    return res


def figures(res: dict) -> list[str]:
    """One trade-off figure per grid; returns their paths relative to the repository root."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    FIGURES.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, g in res["grids"].items():
        pts = [p for p in g["tradeoff"]["dapi"] if not p["failed"]]
        fig, ax = plt.subplots(figsize=(5.2, 3.8))
        x = [100 * p["q_sharing_err_final_rel"] for p in pts]
        y = [p["v_final_rms_dev_pct"] for p in pts]
        ax.plot(x, y, "o-", label="DAPI, beta swept")
        for p, xi, yi in zip(pts, x, y):
            ax.annotate(f"{p['beta']:g}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
        for label, key, marker in (("droop", "droop", "s"), ("consensus", "consensus", "^")):
            r = g["tradeoff"][key]
            ax.plot([100 * r["q_sharing_err_final_rel"]], [r["v_final_rms_dev_pct"]], marker, label=label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("reactive-power sharing error (% of mean |n_i Q_i|)")
        ax.set_ylabel("voltage error, RMS (% of V_ref)")
        ax.set_title(f"{name}: regulation vs reactive sharing (load_step, steady state)", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = FIGURES / f"vf_tradeoff_{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(str(path.relative_to(ROOT)))
    return paths


def _f(x, fmt=".3g") -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else ("∞" if x == math.inf else format(x, fmt))


def _ci(c: dict, scale: float = 1.0) -> str:
    if not c["n"]:
        return "—"
    hw = "" if math.isnan(c["half_width"]) else f" ± {_f(scale * c['half_width'], '.2g')}"
    return f"{_f(scale * c['mean'])}{hw}"


def markdown(res: dict) -> list[str]:
    """The ``vf-results`` block of docs/voltage-frequency.md."""
    lines = [f"From `benchmarks/results_vf.json` (`benchmarks/bench_vf.py`, {res['generated']}; {res['nproc']} cores, "
             f"load average {res['load_average_start'][0]:g} at the start, {res['load_average_end'][0]:g} at the end; "
             "controller times are medians per step of the whole fleet's `act`, on that machine). Restoration: the "
             "last event's restoration time to within 1e-3 rad/s (∞: not restored by the end); nadir: the lowest "
             "frequency deviation after an event; the sharing errors and `final max abs(omega)` over the last second; "
             "`cost` minus the summed V+f reward. The `random_test` rows average the episodes with finite values and "
             "count those restored.", ""]
    if res.get("quick"):
        lines += ["> **Quick run**: fewer scenarios, seeds and gains; a check that the benchmark runs, not a "
                  "measurement.", ""]
    for name, g in res["grids"].items():
        lines += [f"**{name}**", "",
                  "| scenario | controller | restoration (s) | nadir (rad/s) | final max abs(omega) (rad/s) | "
                  "P sharing (%) | Q sharing (%) | max V dev (%) | cost | act (ms) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for sc, by in g["fixed"].items():
            for c, r in by.items():
                fail = " (failed)" if r["failed"] else ""
                lines.append(f"| `{sc}` | {c}{fail} | {_f(r['freq_restoration_time_max_s'])} | "
                             f"{_f(r['freq_nadir_rad_s'])} | {_f(r['freq_final_max_dev_rad_s'])} | "
                             f"{_f(100 * r['p_sharing_err_final_rel'])} | {_f(100 * r['q_sharing_err_final_rel'])} | "
                             f"{_f(r['v_max_dev_pct'])} | {_f(r['cost'])} | {_f(1e3 * r['act_time_median_s'], '.2g')} |")
        for c, r in g["random_test"].items():
            rt = r["freq_restoration_time_max_s"]
            lines.append(f"| `random_test` ({res['seeds']} seeds, mean ± 95 % CI) | {c} | "
                         f"{_ci(rt)} (restored in {rt['n']} of {rt['n_total']}) | {_ci(r['freq_nadir_rad_s'])} | "
                         f"{_ci(r['freq_final_max_dev_rad_s'])} | {_ci(r['p_sharing_err_final_rel'], 100)} | "
                         f"{_ci(r['q_sharing_err_final_rel'], 100)} | {_ci(r['v_max_dev_pct'])} | {_ci(r['cost'])} | — |")
        lines.append("")
    return lines[:-1]


def tradeoff_markdown(res: dict) -> list[str]:
    """The ``vf-tradeoff`` block of docs/voltage-frequency.md: the sweep's points and the figures."""
    lines = [f"DAPI's voltage gain beta swept over {', '.join(f'{b:g}' for b in res['betas'])} (voltage rate "
             f"{res['tradeoff_rate']:g} / (1 + beta) 1/s), `load_step` run for {res['tradeoff_steps']} steps, errors over "
             "the last second (from `benchmarks/results_vf.json`):", "",
             "| grid | reactive sharing error, % (beta: smallest → largest) | voltage RMS error, % of V_ref | "
             "span of the sharing error |", "|---|---|---|---|"]
    for name, g in res["grids"].items():
        pts = [p for p in g["tradeoff"]["dapi"] if not p["failed"]]
        q = [100 * p["q_sharing_err_final_rel"] for p in pts]
        v = [p["v_final_rms_dev_pct"] for p in pts]
        span = (max(q) / min(q)) if q and min(q) > 0 else math.inf
        lines.append(f"| {name} | {', '.join(_f(x, '.2g') for x in q)} | {', '.join(_f(x, '.2g') for x in v)} | "
                     f"× {_f(span, '.3g')} |")
    lines += [""] + [f"![{name}](figures/vf_tradeoff_{name}.png)" for name in res["grids"]]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_vf.json")
    parser.add_argument("--seeds", type=int, default=20, help="episodes of random_test per controller (default 20)")
    parser.add_argument("--quick", action="store_true", help="one scenario, 3 seeds, 3 gains: a smoke test")
    parser.add_argument("--no-figures", action="store_true", help="draw no figures (the committed ones stay)")
    parser.add_argument("--docs-from", type=Path, help="print the docs blocks of this results file and exit")
    args = parser.parse_args(argv)
    if args.docs_from:
        res = json.loads(args.docs_from.read_text())
        print("\n".join(markdown(res) + [""] + tradeoff_markdown(res)))
        return 0
    res = run(3 if args.quick else args.seeds, args.quick)
    res["figures"] = [] if args.no_figures else figures(res)
    args.out.write_text(json.dumps(res, indent=1, allow_nan=True) + "\n")
    log(f"wrote {args.out} and {len(res['figures'])} figures in {res['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
