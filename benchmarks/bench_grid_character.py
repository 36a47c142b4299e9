#!/usr/bin/env python
"""What the droop sees on every shipped grid: the R/X between inverters and the least damping.

Run from the repository root::

    python benchmarks/bench_grid_character.py            # -> benchmarks/results_grid_character.json
    python benchmarks/bench_grid_character.py --out /tmp/x.json

For every shipped grid with its default preset and base load:

- **R/X seen by the droop**: the R/X = Re z / Im z of the effective impedance z_ij between every
  pair of inverters of the network without its loads (the lines and their shunts), Kron-reduced
  onto the inverters (the reduction keeps effective impedances): z_ij = Z_ii + Z_jj - 2 Z_ij with
  Z = pinv(Y_red).
  The median and the range over the pairs; once for the grid as shipped (the inverters behind
  their coupling impedances) and once for the network alone (reduced onto the network buses the
  inverters attach to, the coupling lines left out; distinct buses only), which is what the
  line data give;
- **the least damping ratio** zeta = -Re(lambda) / |lambda| over the oscillatory modes of the droop
  dynamics (phasor physics, u = 0) linearised at the equilibrium the grid settles at (60 s from the
  flat start), by central differences of ``mg_envs.sim.physics.droop_rhs`` in (theta, omega, V).

Nothing is timed (the results do not depend on the machine). stdout is one JSON object (also
``--out``); :func:`markdown` renders docs/model.md's ``model-grid-character`` block.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _pairs_rx(y: np.ndarray) -> np.ndarray:
    """R/X of the effective impedance between every pair of inverters of the reduced network ``y``:
    z_ij = Z_ii + Z_jj - 2 Z_ij with Z the pseudo-inverse of ``y`` (Kron reduction keeps it)."""
    z = np.linalg.pinv(y)
    n = y.shape[0]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            zij = z[i, i] + z[j, j] - 2 * z[i, j]
            out.append(zij.real / zij.imag)
    return np.array(out)


def _rx(grid, preset) -> tuple[np.ndarray, np.ndarray | None]:
    from mg_envs.grids.network import reduce_network

    p, q = np.zeros(grid.n_buses), np.zeros(grid.n_buses)   # the lines only: loads would add shunts
    v = float(np.mean(preset.per_inverter(grid.n_inverters).v_ref_v))
    shipped = _pairs_rx(reduce_network(grid, grid.normally_closed(), p, q, v).y_red)
    couplings = [ln for ln in grid.lines if ln.name.startswith("C") and ln.to_bus in grid.inverter_buses]
    if len(couplings) != grid.n_inverters:
        return shipped, None
    attach = sorted({ln.from_bus for ln in couplings})
    network = replace(grid, lines=tuple(ln for ln in grid.lines if ln not in couplings),
                      n_buses=grid.n_buses - grid.n_inverters, inverter_buses=tuple(attach),
                      bus_names=grid.bus_names[:grid.n_buses - grid.n_inverters], presets={}, default_preset=None,
                      comm_graphs={"none": ()}, default_comm_graph="none", switchable_lines=None,
                      load_buses=tuple(b for b in grid.load_buses if b <= grid.n_buses - grid.n_inverters))
    n_net = network.n_buses
    closed = network.normally_closed()
    return shipped, _pairs_rx(reduce_network(network, closed, p[:n_net], q[:n_net], v).y_red)


def least_damping(grid_name: str) -> tuple[float, float]:
    """(least damping ratio of the oscillatory modes, its |lambda| in 1/s) at the droop equilibrium."""
    from mg_envs.grids.network import reduce_network
    from mg_envs.sim.core import MicrogridCore
    from mg_envs.sim.physics import droop_rhs

    sc = {"name": "steady", "duration_s": 60.0, "initial": {"loads": {"default": "base"}}}
    core = MicrogridCore(1, grid=grid_name, scenario=sc)
    core.reset_row(0)
    for _ in range(600):
        core.step(np.zeros((1, core.n_inv)))
    cfg = core.config[0]
    y = reduce_network(core.grid, cfg.line_closed, cfg.load_p_w, cfg.load_q_var, core.v_nominal).y_red
    g, b = y.real[None], y.imag[None]
    n = core.n_inv
    x0 = np.concatenate([np.arctan2(core.zi[0], core.zr[0]), core.omega[0], core.v[0]])

    def f(x):
        th, om, v = x[:n], x[n:2 * n], x[2 * n:]
        _, _, dom, dv, _, _ = droop_rhs(np.cos(th)[None], np.sin(th)[None], om[None], v[None], np.zeros((1, n)),
                                        g, b, core.params, True)
        return np.concatenate([om, dom[0], dv[0]])

    jac = np.empty((3 * n, 3 * n))
    for k in range(3 * n):
        step = 1e-6 * max(1.0, abs(x0[k]))
        e = np.zeros(3 * n)
        e[k] = step
        jac[:, k] = (f(x0 + e) - f(x0 - e)) / (2 * step)
    lam = np.linalg.eigvals(jac)
    osc = lam[np.abs(lam.imag) > 1e-6 * np.abs(lam).max()]
    zeta = -osc.real / np.abs(osc)
    k = int(np.argmin(zeta))
    return float(zeta[k]), float(np.abs(osc[k]))


def run() -> dict:
    from mg_envs.grids.grid_io import load_grid, shipped_grids
    from mg_envs.grids.presets import get_preset

    rows = []
    for name in shipped_grids():
        print(name, file=sys.stderr)
        grid = load_grid(name)
        shipped, network = _rx(grid, get_preset(None, grid))
        zeta, lam = least_damping(name)
        rows.append({"grid": name, "n_inverters": grid.n_inverters,
                     "rx_median": float(np.median(shipped)), "rx_min": float(shipped.min()),
                     "rx_max": float(shipped.max()),
                     "rx_network_median": None if network is None else float(np.median(network)),
                     "rx_network_min": None if network is None else float(network.min()),
                     "rx_network_max": None if network is None else float(network.max()),
                     "least_damping_ratio": zeta, "least_damped_mode_abs_1_s": lam})
    return {"benchmark": "bench_grid_character", "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "grids": rows}


def _g(x: float) -> str:
    """Two significant digits; 0 for round-off (a lossless grid's R/X is 0 up to 1e-16)."""
    return "0" if abs(x) < 1e-9 else f"{x:.2g}"


def markdown(res: dict) -> list[str]:
    """docs/model.md's ``model-grid-character`` block (lines)."""
    lines = ["| grid | inverters | R/X seen by the droop: median (range) | R/X of the network alone: median (range) | "
             "least damping ratio | its \\|λ\\| (1/s) |", "|---|---|---|---|---|---|"]
    for r in res["grids"]:
        net = ("— (no coupling impedances)" if r["rx_network_median"] is None else
               f"{_g(r['rx_network_median'])} ({_g(r['rx_network_min'])} to {_g(r['rx_network_max'])})")
        lines.append(f"| `{r['grid']}` | {r['n_inverters']} | {_g(r['rx_median'])} ({_g(r['rx_min'])} to "
                     f"{_g(r['rx_max'])}) | {net} | {r['least_damping_ratio']:.3f} | {r['least_damped_mode_abs_1_s']:.3g} |")
    lines += ["", "From `benchmarks/results_grid_character.json` (`bench_grid_character.py`): R/X of the effective "
              "impedance between every pair of inverters (the network without its loads); the damping of the droop "
              "dynamics (phasor, u = 0) linearised at the equilibrium."]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_grid_character.json")
    args = parser.parse_args(argv)
    res = run()
    text = json.dumps(res, indent=1)
    args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    sys.exit(main())
