#!/usr/bin/env python
"""The RK4 error of the default substep on every shipped grid, per unit, against a reference
100 times finer.

Run from the repository root::

    python benchmarks/bench_rk4.py                  # every shipped grid and preset -> results_rk4.json
    python benchmarks/bench_rk4.py --out /tmp/x.json
    python benchmarks/bench_rk4.py --quick --out /tmp/x.json   # the paper grid only, reference 10x finer

For every shipped grid (and, on the paper's 120 V grids, both the ``paper`` and ``stressed``
presets) the grid's own ``load_step`` scenario runs from its flat start for 6 s (60 control
steps of 0.1 s, the load step at 5 s included) with inputs redrawn uniformly in [-1, 1] at every
step (``numpy.random.default_rng(0)``: the worst case, every step starts a fresh transient), once
with the automatic substep (``max_substep_s="auto"``: n_sub substeps of h) and once with
substeps of h / 100 (100 n_sub). The error is the largest difference over the run and over the
inverters at the end of every control step: the voltage amplitude per unit of V_ref, the
frequency deviation per unit of 2 pi f0, the active and reactive powers per unit of the
inverter's rating. It also runs with the current limit on (``current_limit=True``) on the grids
whose inverters are rated. Accuracy does not depend on the machine's load; the time of the runs
is not measured.

stdout is one JSON object (also written to ``--out``, default ``benchmarks/results_rk4.json``);
:func:`markdown` renders docs/model.md's ``model-rk4-error`` block (``benchmarks/update_docs.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REFINE = 100
STEPS = 60


def cases() -> list[tuple[str, str | None]]:
    from mg_envs.grids.grid_io import load_grid, shipped_grids

    out = []
    for name in shipped_grids():
        grid = load_grid(name)
        for preset in (sorted(grid.presets) if grid.presets else ["paper", "stressed"]):
            out.append((name, preset))
    return out


def _run(grid: str, preset: str, limit: bool, substep):
    from mg_envs.sim.core import MicrogridCore

    core = MicrogridCore(1, grid=grid, preset=preset, scenario="load_step", max_substep_s=substep,
                         current_limit=limit)
    core.reset_row(0, seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (STEPS, 1, core.n_inv))
    out = np.empty((4, STEPS, core.n_inv))
    for k in range(STEPS):
        core.step(actions[k])
        out[:, k] = core.v[0], core.omega[0], core.p[0], core.q[0]
    return out, core


def measure(grid: str, preset: str, limit: bool = False) -> dict:
    got, core = _run(grid, preset, limit, "auto")
    h = core.dt / core.n_sub
    ref, fine = _run(grid, preset, limit, h / REFINE * (1 + 1e-9))
    rated = core.s_rated if core.s_rated is not None else np.full(core.n_inv, np.nan)
    dv, dw, dp, dq = np.abs(got - ref)
    return {
        "grid": grid, "preset": preset, "current_limit": limit, "n_inverters": core.n_inv,
        "network": core.network, "v_ref_v": float(np.max(core.v_ref)), "f0_hz": core.grid.f0_hz,
        "fastest_eigenvalue": float(core.fastest_eigenvalue), "n_sub": int(core.n_sub), "substep_ms": h * 1e3,
        "reference_n_sub": int(fine.n_sub), "reference_substep_ms": core.dt / fine.n_sub * 1e3,
        "err_v_pu": float((dv / core.v_ref).max()), "err_v_v": float(dv.max()),
        "err_omega_pu": float(dw.max() / (2 * math.pi * core.grid.f0_hz)),
        "err_p_pu": float((dp / rated).max()), "err_q_pu": float((dq / rated).max()),
        "failed": any(f is not None for f in core.failure + fine.failure),
    }


def run(quick: bool = False) -> dict:
    from mg_envs.grids.presets import V_REF_PAPER_V

    global REFINE
    if quick:
        REFINE = 10
    rows = []
    for grid, preset in cases()[:1] if quick else cases():
        print(f"{grid} / {preset}", file=sys.stderr)
        rows.append(measure(grid, preset))
        if rows[-1]["grid"] != "ieee14_paper" or preset == "stressed":
            print(f"{grid} / {preset}, current limit on", file=sys.stderr)
            rows.append(measure(grid, preset, True))
    return {"benchmark": "bench_rk4", "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "load_average_start": list(os.getloadavg()), "steps": STEPS, "refine": REFINE,
            "bound_pu": 1e-6 / V_REF_PAPER_V, "cases": rows}


def _e(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.1e}"


def markdown(res: dict) -> list[str]:
    """docs/model.md's ``model-rk4-error`` block (lines) of a result of :func:`run`."""
    lines = ["| grid | preset | current limit | inverters | network | V_ref (V) | \\|λ_max\\| (1/s) | n_sub × h | "
             "reference | max \\|ΔV\\| (p.u. of V_ref) | max \\|Δω\\| (p.u. of 2π f0) | max \\|ΔP\\|, \\|ΔQ\\| (p.u. of S_n) |",
             "|" + "---|" * 12]
    for r in res["cases"]:
        lines.append(f"| `{r['grid']}` | {r['preset']} | {'on' if r['current_limit'] else 'off'} | {r['n_inverters']} | "
                     f"{r['network']} | {r['v_ref_v']:.5g} | {r['fastest_eigenvalue']:.3g} | "
                     f"{r['n_sub']} × {r['substep_ms']:.2f} ms | {r['reference_n_sub']} × "
                     f"{r['reference_substep_ms'] * 1e3:.1f} µs | {_e(r['err_v_pu'])} | {_e(r['err_omega_pu'])} | "
                     f"{_e(max(r['err_p_pu'], r['err_q_pu']))} |")
    text = []
    for on in (False, True):
        rows = [r for r in res["cases"] if r["current_limit"] == on]
        if rows:
            worst = max(rows, key=lambda r: r["err_v_pu"])
            over = sum(r["err_v_pu"] > res["bound_pu"] for r in rows)
            text.append(f"with the current limit {'on' if on else 'off'} the largest voltage error is "
                        f"{_e(worst['err_v_pu'])} p.u. (`{worst['grid']}`, {worst['preset']}; {over} of {len(rows)} "
                        "cases above the bound)")
    lines += ["", f"Against the bound of {_e(res['bound_pu'])} p.u. (1e-6 V on the paper's 169.7 V): "
              + "; ".join(text) + f". From `benchmarks/results_rk4.json`: `bench_rk4.py`, {res['steps']} control "
              "steps of each grid's `load_step` (the step at 5 s) from the flat start, inputs redrawn at random every "
              f"step, against substeps {res['refine']} times shorter."]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_rk4.json")
    parser.add_argument("--quick", action="store_true", help="the paper grid only, a reference 10 times finer")
    args = parser.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    res = run(args.quick)
    text = json.dumps(res, indent=1)
    args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    sys.exit(main())
