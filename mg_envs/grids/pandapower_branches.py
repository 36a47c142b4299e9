"""Pieces of the pandapower import that stand alone: a two-winding transformer as the pi model
pandapower's own power flow uses, a checked pandapower index and value, and the communication tree that
joins the inverters along the shortest electrical paths (:func:`nearest_tree`).
"""

from __future__ import annotations

import math

import numpy as np

from mg_envs import validate as check
from mg_envs.errors import GridError


def value(row, key: str, where: str, *, minimum: float | None = None, positive: bool = False,
           maximum: float | None = None) -> float:
    """The column ``key`` of an element's row as a finite float in range, else GridError naming
    the element in pandapower's numbering."""
    value = row[key]
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    ok = (math.isfinite(x) and not isinstance(value, (bool, np.bool_))
          and (minimum is None or x >= minimum) and (not positive or x > 0) and (maximum is None or x <= maximum))
    if not ok:
        need = " > 0" if positive else (f" >= {minimum:g}" if minimum is not None else "")
        need += f" and <= {maximum:g}" if maximum is not None else ""
        raise GridError(f"pandapower net: {where} has {key}={value!r}; expected a finite number{need}")
    return x


def trafo_pi(tr, where: str, z_ohm: complex, sn_mva: float, vn_lv_kv: float, refer_lv: float):
    """(x, r, whole shunt admittance) of a transformer's pi model, referred to v_base.

    pandapower's T model has half the leakage impedance ``z_ohm`` on each side of the magnetising
    admittance ``y_m = g + j b`` (g from ``pfe_kw``, b = -sqrt((i0 S)^2 - pfe^2) / V^2, inductive);
    the star-delta transformation gives the series impedance ``z_a z_b / z_m + z_a + z_b`` and equal
    shunts ``z_b / sum`` at both ends (z_a = z_b = z / 2, z_m = 1 / y_m), as in pandapower's power flow."""
    pfe = value(tr, "pfe_kw", where, minimum=0.0) * 1e-3 if "pfe_kw" in tr else 0.0
    i0 = value(tr, "i0_percent", where, minimum=0.0) if "i0_percent" in tr else 0.0
    if pfe == 0.0 and i0 == 0.0:
        return z_ohm.imag, z_ohm.real, 0j
    for key in ("leakage_resistance_ratio_hv", "leakage_reactance_ratio_hv"):
        ratio = tr.get(key) if hasattr(tr, "get") else None
        if ratio is not None and np.isfinite(float(ratio)) and float(ratio) != 0.5:
            raise GridError(f"pandapower net: {where} has {key}={float(ratio):g}; only the symmetric T model "
                            "(0.5) is converted")
    b_mva = -math.sqrt(max((i0 / 100 * sn_mva) ** 2 - pfe**2, 0.0))
    y_m = complex(pfe, b_mva) / vn_lv_kv**2 / refer_lv            # S, referred to v_base
    za = zb = 0.5 * z_ohm
    zm = 1.0 / y_m
    total = za * zb + za * zm + zb * zm
    series = total / zm
    return series.imag, series.real, 2.0 / (total / zb)


def pandapower_index(value, where: str) -> int:
    """A pandapower element index: an int (a numpy integer too), never a bool or 1.5."""
    if not isinstance(value, (float, np.floating)):
        try:
            return check.integer(value, where, GridError, minimum=0)
        except GridError:
            pass
    raise GridError(f"{where}={value!r}; expected an integer pandapower index >= 0")


def nearest_tree(n_buses, lines, inv_buses, edges, omega0):
    """The minimum spanning tree of ``edges`` weighted by the impedance distance between the
    inverters' buses (resistance distance of the network with weights |y| of closed lines)."""
    lap = np.zeros((n_buses, n_buses))
    for ln in lines:
        if not ln.normally_open:
            a, b = ln.from_bus - 1, ln.to_bus - 1
            y = 1.0 / abs(complex(ln.r_ohm, omega0 * ln.l_mh * 1e-3))
            lap[a, a] += y
            lap[b, b] += y
            lap[a, b] -= y
            lap[b, a] -= y
    pinv = np.linalg.pinv(lap)
    bus = [b - 1 for b in inv_buses]

    def dist(i, j):
        a, b = bus[i - 1], bus[j - 1]
        return pinv[a, a] + pinv[b, b] - 2 * pinv[a, b]

    # Kruskal on the candidate edges; ties broken by the edge order
    parent = list(range(len(inv_buses) + 1))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    tree = []
    for i, j in sorted(edges, key=lambda e: (round(dist(*e), 12), e)):
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[ri] = rj
            tree.append((i, j))
    return tuple(sorted(tree))
