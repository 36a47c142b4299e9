"""Text the generators of several pages share: what a controller is held to.

A ``held_to`` record (written by ``bench_controllers.py``, ``agents_results.py`` and
``make_baseline_figures.py``) says what a controller optimises or obeys: ``box_v`` (the soft
voltage box in V, or None), ``horizon`` (H_p, or None), ``weights`` (``q``, ``r``, ``s``,
``input_term``, or None); PPO's also ``band_penalty_outside_frac`` and ``trained_on``,
consensus's ``gains_per_s``, droop's ``input_v``. Pure text, no package imports.
"""

from __future__ import annotations


def weights_text(w: dict) -> str:
    """``Q, R, S = 1, 5, 0.2 on Δu`` from a weights record."""
    term = "Δu" if w["input_term"] == "delta_u" else "u"
    return f"Q, R, S = {w['q']:g}, {w['r']:g}, {w['s']:g} on {term}"


def box_text(box) -> str:
    """``170–171 V`` from a (v_min_v, v_max_v) pair."""
    return f"{box[0]:.4g}–{box[1]:.4g} V"


def held_to_text(h: dict | None) -> str:
    """What a controller is held to, in one table cell, from its ``held_to`` record."""
    if not h:
        return "-"
    if h.get("box_v") is not None:
        return f"box {box_text(h['box_v'])}, H_p = {h['horizon']}, {weights_text(h['weights'])}"
    if "trained_on" in h:
        t, band = h["trained_on"], h["band_penalty_outside_frac"]
        return (f"no box; its training reward ({weights_text(h['weights'])}, penalty outside "
                f"{1 - band:g}–{1 + band:g} V_ref) on `{t['scenario']}` at T_s = {t['control_period_s']:g} s")
    if "gains_per_s" in h:
        return "no box; gains " + ", ".join(f"{k} = {v:g} 1/s" for k, v in h["gains_per_s"].items())
    return f"nothing (u = {h.get('input_v', 0.0):g} V)"
