"""pandapower networks to grids (needs the ``pandapower`` extra: ``pip install mg-envs[pandapower]``).

:func:`from_pandapower` turns a balanced pandapower network into an islanded :class:`Grid`
with grid-forming inverters at chosen buses. The way back, a grid to a pandapower network whose
AC power flow checks the simulator, is :mod:`mg_envs.grids.pandapower_export`.

Conventions of the conversion (the grid model is a series R-L network at one voltage level):

- every impedance is referred to the voltage level of the inverter buses (``v_base``), so the
  grid's voltages are line-to-line rms volts of that level and its powers are three-phase;
- buses joined by closed bus-bus switches are one bus (a closed switch between two voltage levels
  is an error); a line or transformer whose ends are one bus is bypassed and left out; a line that
  is out of service or has an open line switch becomes a normally open line (a tie switch
  scenarios may close); an element at an out-of-service bus is out of service, as in pandapower;
  a bus that no line, transformer or inverter touches (e.g. behind an open bus-bus switch) is
  isolated, as pandapower's power flow finds it, and is left out with its loads;
- a line is a pi model: its series impedance and its shunt admittance (``c_nf_per_km``,
  ``g_us_per_km``), half at each end, as pandapower models it;
- a two-winding transformer is pandapower's T model (vk, vkr on its rating, the leakage split
  half and half between its windings, the magnetising admittance from ``pfe_kw`` and
  ``i0_percent`` in the middle) turned into the equivalent pi model by the star-delta
  transformation, as pandapower's power flow does; off-nominal taps and phase shift are dropped
  (the shift is exact to drop when, as in the CIGRE networks, no loop closes through
  transformers);
- loads are constant impedance drawing their rated ``p_mw``, ``q_mvar`` at the nominal voltage;
- each inverter gets its own bus behind a coupling impedance (its output filter or interface
  transformer) of ``coupling_x_pu`` on its own rating, with ``coupling_r_over_x``; with
  ``coupling_x_pu=None`` the inverters sit at the network buses themselves.

Every value is checked; an error names the element in pandapower's numbering and naming
(``line 3 ('L3') has parallel=0``, ``bus 4 ('B3', 0.4 kV)``).

Droop gains are scaled to ratings: ``m_i = freq_droop * 2 pi f0 / S_i`` (rad/s per W) and
``n_i = volt_droop * V_ref / S_i`` (V per var), set points share the base load in proportion to
the ratings, so that at the base load frequency and voltages start near nominal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mg_envs import validate as check
from mg_envs.errors import GridError
from mg_envs.grids.grid import MAX_F0_HZ, MIN_F0_HZ, Grid, Line, check_grid_name, electrical_neighbours
from mg_envs.grids.pandapower_branches import nearest_tree, pandapower_index, trafo_pi
from mg_envs.grids.pandapower_branches import value as _value
from mg_envs.grids.presets import Preset


def require_pandapower():
    try:
        import pandapower
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "pandapower is needed to convert networks: pip install 'mg-envs[pandapower]'"
        ) from None
    return pandapower


_UNSUPPORTED = ("trafo3w", "impedance", "ward", "xward", "dcline", "shunt", "svc", "tcsc", "ssc")


def _bus_label(net, b: int) -> str:
    """``bus 3 ('B2', 0.4 kV)``: a bus as pandapower numbers and names it."""
    name = net.bus.name.at[b] if "name" in net.bus else None
    named = f"{name!r}, " if isinstance(name, str) else ""
    return f"bus {b} ({named}{float(net.bus.vn_kv.at[b]):g} kV)"


def _element(table: str, idx, row) -> str:
    """``line 3 ('L3')``: an element as pandapower numbers and names it."""
    name = row.get("name") if hasattr(row, "get") else None
    return f"{table} {idx}" + (f" ({name!r})" if isinstance(name, str) else "")


def _merge_buses(net) -> dict[int, int]:
    """pandapower bus index -> representative index, joining closed bus-bus switches.

    A closed switch between buses of different nominal voltages is refused by name (pandapower's
    diagnostic flags it too: it short-circuits the transformers between the two levels)."""
    parent = {int(b): int(b) for b in net.bus.index[net.bus.in_service.astype(bool)]}

    def find(b):
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        return b

    sw = net.switch
    for idx, s in sw[(sw.et == "b") & sw.closed.astype(bool)].iterrows():
        a, b = int(s.bus), int(s.element)
        if a in parent and b in parent:
            if float(net.bus.vn_kv.at[a]) != float(net.bus.vn_kv.at[b]):
                raise GridError(
                    f"pandapower net: closed {_element('switch', idx, s)} joins {_bus_label(net, a)} and "
                    f"{_bus_label(net, b)}, two voltage levels; expected a bus-bus switch between buses of one "
                    "vn_kv (open it, or join the levels by a transformer)")
            ra, rb = find(a), find(b)
            parent[max(ra, rb)] = min(ra, rb)
    return {b: find(b) for b in parent}


def _der_table(net):
    """(pandapower bus, rating in VA, label) of every in-service sgen, storage and gen."""
    out = []
    for table in ("sgen", "storage", "gen"):
        df = getattr(net, table)
        for idx, row in df[df.in_service.astype(bool)].iterrows():
            label = f"{table} {idx} ({row['name']})"
            sn = row.get("sn_mva", float("nan"))
            try:
                # the rating covers the DER's rated active power too: a unit whose data give an
                # sn_mva below its p_mw (CIGRE MV's Battery 1: 0.2 MVA, 0.6 MW) is rated at its p_mw
                powers = [abs(float(row[k])) for k in ("p_mw", "max_p_mw", "min_p_mw")
                          if k in row and row[k] is not None and np.isfinite(float(row[k]))]
                rated = [float(sn)] if np.isfinite(sn) and sn > 0 else []
                rating = max(rated + powers) if rated + powers else math.nan
            except (TypeError, ValueError):
                rating = math.nan
            if not (math.isfinite(rating) and rating > 0):
                raise GridError(f"pandapower net: {label} has sn_mva={sn!r} and p_mw={row.p_mw!r}, so no rating; "
                                "expected a positive sn_mva or p_mw, or pass ratings_va")
            out.append((int(row.bus), rating * 1e6, label))
    return out


def _check_keywords(words: dict) -> None:
    """The numeric keywords of :func:`from_pandapower` as finite numbers in range (named)."""
    ranges = {"coupling_r_over_x": {"minimum": 0.0}, "load_scale": {"minimum": 0.0}, "v_ref_pu": {"positive": True},
              "freq_droop": {"positive": True}, "volt_droop": {"positive": True}, "tau_s": {"positive": True},
              "u_max_frac": {"positive": True, "maximum": 1.0}}
    for key, bounds in ranges.items():
        check.number(words[key], key, GridError, **bounds)
    if words["coupling_x_pu"] is not None:
        check.number(words["coupling_x_pu"], "coupling_x_pu", GridError, positive=True)
    check.string(words["preset_name"], "preset_name", GridError)


def from_pandapower(
    net,
    inverter_buses: "Sequence[int] | str",
    *,
    name: str = "pandapower_grid",
    description: str = "",
    source: str = "",
    ratings_va: "Sequence[float] | None" = None,
    coupling_x_pu: float | None = 0.05,
    coupling_r_over_x: float = 0.1,
    load_scale: float = 1.0,
    drop_loads: Sequence[int] = (),
    v_ref_pu: float = 1.0,
    freq_droop: float = 0.01,
    volt_droop: float = 0.02,
    tau_s: float = 0.1,
    u_max_frac: float = 0.1,
    preset_name: str = "nominal",
) -> Grid:
    """An islanded :class:`Grid` of a pandapower network (the external grid is dropped).

    Args:
        net: a pandapower network (balanced: lines, 2-winding transformers, switches, loads).
        inverter_buses: pandapower bus indices of the inverters, or ``"der"``: one inverter per
            in-service ``sgen``, ``storage`` and ``gen`` row, in that order.
        name, description, source: the grid's identifier and documentation.
        ratings_va: apparent-power rating of every inverter (VA). Default: for ``"der"`` the
            DER's ``sn_mva``, or its rated active power (``p_mw``, ``max_p_mw``, ``min_p_mw``)
            where that is larger; otherwise an equal share of 1.25 times the base load.
        coupling_x_pu: reactance of each inverter's coupling impedance, per unit of its rating
            (``None``: no coupling bus; the inverter buses must then differ).
        coupling_r_over_x: R/X of the coupling impedance.
        load_scale: factor on every kept load; drop_loads: pandapower load indices left out.
        v_ref_pu: the inverters' voltage reference, per unit of the inverter buses' level.
        freq_droop, volt_droop: frequency (fraction of 2 pi f0) and voltage (fraction of V_ref)
            deviation at rated power: ``m = freq_droop 2 pi f0 / S``, ``n = volt_droop V_ref / S``.
        tau_s: power measurement filter time constant (s); u_max_frac: action scale.
        preset_name: name of the preset stored in the grid (its default preset).
    """
    _check_keywords(dict(coupling_x_pu=coupling_x_pu, coupling_r_over_x=coupling_r_over_x, load_scale=load_scale,
                         v_ref_pu=v_ref_pu, freq_droop=freq_droop, volt_droop=volt_droop, tau_s=tau_s,
                         u_max_frac=u_max_frac, preset_name=preset_name))
    check_grid_name(name, "from_pandapower: the grid")
    for table in _UNSUPPORTED:
        df = getattr(net, table, None)
        if df is not None and len(df) and df.in_service.astype(bool).any():
            active = df[df.in_service.astype(bool)]
            shown = ", ".join(_element(table, i, row) for i, row in list(active.iterrows())[:3])
            raise GridError(f"pandapower net: {len(active)} {table} element(s) in service ({shown}); only lines, "
                            "2-winding transformers, switches, loads and DER are converted (set them out of service)")
    f0 = _value({"f_hz": getattr(net, "f_hz", None)}, "f_hz", "the network", minimum=MIN_F0_HZ, maximum=MAX_F0_HZ)
    omega0 = 2 * math.pi * f0
    rep = _merge_buses(net)

    def in_service(b) -> bool:
        return int(b) in rep

    if isinstance(inverter_buses, str):
        if inverter_buses != "der":
            raise GridError(f"inverter_buses={inverter_buses!r}; expected a list of bus indices or 'der'")
        ders = _der_table(net)
        if not ders:
            raise GridError("inverter_buses='der' but the net has no in-service sgen, storage or gen")
        pp_buses = [d[0] for d in ders]
        labels = [d[2] for d in ders]
        if ratings_va is None:
            ratings_va = [d[1] for d in ders]
    else:
        if not isinstance(inverter_buses, (list, tuple, np.ndarray)):
            raise GridError(f"inverter_buses={inverter_buses!r}; expected a list of bus indices or 'der'")
        pp_buses = [pandapower_index(b, f"inverter_buses[{k}]") for k, b in enumerate(inverter_buses)]
        labels = [f"bus {b}" for b in pp_buses]
    if not pp_buses:
        raise GridError("inverter_buses is empty; a microgrid needs one inverter")
    for b, lab in zip(pp_buses, labels):
        if not in_service(b):
            raise GridError(f"pandapower net: inverter_buses ({lab}) refers to bus {b}, which is missing or out of service")
    levels = {float(net.bus.vn_kv.at[b]) for b in pp_buses}
    if len(levels) != 1:
        raise GridError(f"inverter_buses lie at several voltage levels {sorted(levels)} kV; expected one")
    v_base_kv = _value(net.bus.loc[pp_buses[0]], "vn_kv", _bus_label(net, pp_buses[0]), positive=True)
    if coupling_x_pu is None:
        seen: dict[int, int] = {}
        for b in pp_buses:
            if rep[b] in seen:
                first = seen[rep[b]]
                same = "is" if first == b else f"is joined by closed switches to {_bus_label(net, first)}, which is"
                raise GridError(f"pandapower net: inverter_buses: {_bus_label(net, b)} {same} another inverter's bus; "
                                "with coupling_x_pu=None every inverter needs its own bus (or give coupling_x_pu)")
            seen[rep[b]] = b

    def refer(vn_kv: float) -> float:
        return (v_base_kv / float(vn_kv)) ** 2

    # the branches, as (name, pandapower end buses, x and r in ohm and the whole shunt admittance
    # in siemens, referred to v_base, closed)
    branches = []
    sw = net.switch
    open_line_sw = set(int(e) for e in sw[(sw.et == "l") & ~sw.closed.astype(bool)].element)
    # the end at which a line is switched off: "from", "to" or "both" (pandapower keeps a line open
    # at one end connected at the other, charged)
    open_ends: dict[int, set] = {}
    for _, row in sw[(sw.et == "l") & ~sw.closed.astype(bool)].iterrows():
        open_ends.setdefault(int(row.element), set()).add(int(row.bus))
    open_trafo_sw = set(int(e) for e in sw[(sw.et == "t") & ~sw.closed.astype(bool)].element)
    for idx, ln in net.line.iterrows():
        where = _element("line", idx, ln)
        ends = (int(ln.from_bus), int(ln.to_bus))
        if not all(in_service(b) for b in ends):
            continue  # pandapower takes a line at an out-of-service bus out of service
        parallel = ln.parallel
        if isinstance(parallel, (bool, np.bool_)) or not (float(parallel) >= 1 and float(parallel) == int(parallel)):
            raise GridError(f"pandapower net: {where} has parallel={parallel!r}; expected an integer >= 1")
        length = _value(ln, "length_km", where, positive=True)
        r_km = _value(ln, "r_ohm_per_km", where, minimum=0.0)
        x_km = _value(ln, "x_ohm_per_km", where, positive=True)
        c_km = _value(ln, "c_nf_per_km", where, minimum=0.0) if "c_nf_per_km" in ln else 0.0
        g_km = _value(ln, "g_us_per_km", where, minimum=0.0) if "g_us_per_km" in ln else 0.0
        to_base = refer(_value(net.bus.loc[ends[0]], "vn_kv", _bus_label(net, ends[0]), positive=True))
        k = to_base * length / int(parallel)
        y_sh = complex(g_km * 1e-6, omega0 * c_km * 1e-9) * length * int(parallel) / to_base
        at = open_ends.get(int(idx), set())
        open_at = "both" if not bool(ln.in_service) or len(at) != 1 else ("from" if ends[0] in at else "to")
        branches.append((f"L{idx}", ends, x_km * k, r_km * k, y_sh, bool(ln.in_service) and idx not in open_line_sw,
                         open_at))
    for idx, tr in net.trafo.iterrows():
        where = _element("trafo", idx, tr)
        ends = (int(tr.hv_bus), int(tr.lv_bus))
        if not all(in_service(b) for b in ends):
            continue
        sn = _value(tr, "sn_mva", where, positive=True)
        vn_lv = _value(tr, "vn_lv_kv", where, positive=True)
        vk = _value(tr, "vk_percent", where, positive=True)
        vkr = _value(tr, "vkr_percent", where, minimum=0.0, maximum=vk)
        z_base = vn_lv**2 / sn * refer(vn_lv)
        z, r = vk / 100 * z_base, vkr / 100 * z_base
        x = math.sqrt(max(z * z - r * r, 0.0))
        if not x > 0:
            raise GridError(f"pandapower net: {where} has no reactance (vk_percent={vk:g}, vkr_percent={vkr:g}); "
                            "expected vk_percent > vkr_percent")
        x, r, y_sh = trafo_pi(tr, where, complex(r, x), sn, vn_lv, refer(vn_lv))
        branches.append((f"T{idx}", ends, x, r, y_sh, bool(tr.in_service) and idx not in open_trafo_sw, "both"))

    # the grid's buses: the merged buses a branch or an inverter touches (a bus left with neither,
    # e.g. behind an open bus-bus switch, is isolated: pandapower's power flow leaves it unsupplied,
    # and it is dropped with its loads)
    used = {rep[b] for b in pp_buses}
    for _, (a, b), *_ in branches:
        if rep[a] != rep[b]:
            used.update((rep[a], rep[b]))
    reps = sorted(used)
    number = {r: k + 1 for k, r in enumerate(reps)}   # representative -> 1-based grid bus
    inv_net_bus = [number[rep[b]] for b in pp_buses]
    lines: list[Line] = []
    for bname, (a, b), x, r, y_sh, closed, open_at in branches:
        if rep[a] == rep[b]:
            continue  # both ends merged by closed bus-bus switches: the switch bypasses the branch
        lines.append(Line(bname, number[rep[a]], number[rep[b]], x / omega0 * 1e3, r, normally_open=not closed,
                          g_shunt_us=y_sh.real * 1e6, b_shunt_us=y_sh.imag * 1e6,
                          open_at=open_at if y_sh != 0 else "both"))

    n_net = len(reps)
    load_p = np.zeros(n_net)
    load_q = np.zeros(n_net)
    drop = {pandapower_index(i, f"drop_loads[{k}]") for k, i in enumerate(drop_loads)}
    unknown = sorted(drop - {int(i) for i in net.load.index})
    if unknown:
        raise GridError(f"drop_loads names loads {unknown} that the net does not have; its loads are "
                        f"{[int(i) for i in net.load.index][:20]}")
    for idx, ld in net.load.iterrows():
        if not bool(ld.in_service) or int(idx) in drop or not in_service(ld.bus) or rep[int(ld.bus)] not in number:
            continue
        where = _element("load", idx, ld)
        b = number[rep[int(ld.bus)]] - 1
        scaling = _value(ld, "scaling", where, minimum=0.0)
        load_p[b] += _value(ld, "p_mw", where) * scaling * 1e6 * load_scale
        load_q[b] += _value(ld, "q_mvar", where) * scaling * 1e6 * load_scale
    n_inv = len(pp_buses)
    if ratings_va is None:
        total = 1.25 * math.hypot(load_p.sum(), load_q.sum())
        ratings_va = [total / n_inv] * n_inv
    values = check.numbers(ratings_va, "ratings_va", GridError, positive=True, unit="VA")
    ratings = np.atleast_1d(np.asarray(values, dtype=float))
    if ratings.shape != (n_inv,) or not np.all(ratings > 0):
        raise GridError(f"ratings_va has {ratings.size} values {ratings.tolist()}; expected {n_inv} positive ratings (VA)")
    v_base = v_base_kv * 1e3
    bus_names = [str(net.bus.name.at[r]) if net.bus.name.at[r] is not None else f"bus {r}" for r in reps]
    if coupling_x_pu is None:
        inv_buses = inv_net_bus
        n_buses = n_net
    else:
        n_buses = n_net + n_inv
        inv_buses = list(range(n_net + 1, n_buses + 1))
        for k in range(n_inv):
            x = coupling_x_pu * v_base**2 / ratings[k]
            lines.append(Line(f"C{k + 1}", inv_net_bus[k], inv_buses[k], x / omega0 * 1e3, x * coupling_r_over_x))
            bus_names.append(f"inverter {k + 1}: {labels[k]}")
        load_p = np.concatenate([load_p, np.zeros(n_inv)])
        load_q = np.concatenate([load_q, np.zeros(n_inv)])
    # neighbours along the network, at the buses the inverters attach to (couplings left out),
    # thinned to the spanning tree of least electrical distance (inverters at lateral ends are
    # all adjacent to each other, which would make the graph complete)
    net_lines = lines[: len(lines) - (0 if coupling_x_pu is None else n_inv)]
    adjacent = electrical_neighbours(n_net, net_lines, inv_net_bus)
    electrical = nearest_tree(n_net, net_lines, inv_net_bus, adjacent, omega0)
    star = tuple((1, k) for k in range(2, n_inv + 1))
    chain = tuple((k, k + 1) for k in range(1, n_inv))
    share = ratings / ratings.sum()
    v_ref = v_ref_pu * v_base
    preset = Preset(
        name=preset_name,
        p_ref_w=tuple(float(x) for x in share * load_p.sum()),
        q_ref_var=tuple(float(x) for x in share * load_q.sum()),
        m_rad_s_per_w=tuple(float(x) for x in freq_droop * omega0 / ratings),
        n_v_per_var=tuple(float(x) for x in volt_droop * v_ref / ratings),
        v_ref_v=float(v_ref), tau_s=float(tau_s),
        base_load_p_w=tuple(float(x) for x in load_p), base_load_q_var=tuple(float(x) for x in load_q),
        step_load_p_w=tuple(float(x) for x in load_p), step_load_q_var=tuple(float(x) for x in load_q),
        u_max_frac=float(u_max_frac), s_rated_va=tuple(float(x) for x in ratings),
    )
    return Grid(
        name=name, n_buses=n_buses, lines=tuple(lines), inverter_buses=tuple(inv_buses),
        load_buses=tuple(int(b) + 1 for b in np.flatnonzero((load_p != 0) | (load_q != 0))),
        comm_graphs={"electrical": electrical, "adjacent": adjacent, "star": star, "chain": chain},
        default_comm_graph="electrical", f0_hz=f0, description=description, source=source,
        v_base_v=v_base, bus_names=tuple(bus_names), presets={preset_name: preset},
        default_preset=preset_name,
    )
