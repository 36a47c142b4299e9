"""Helpers shared by the three env faces: keyword checking, spaces and per-agent infos."""

from __future__ import annotations

import importlib.util
import inspect

import numpy as np
from gymnasium import spaces

from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import did_you_mean
from mg_envs.sim.observation import OBS_CLIP, OBS_DIM
from mg_envs.sim.vf_task import VF_OBS_DIM

#: The keywords every face accepts (those of :class:`MicrogridCore`, plus ``render_mode``).
CORE_KEYWORDS = tuple(
    name for name, p in inspect.signature(MicrogridCore.__init__).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY
)
#: ``rgb_array`` draws with matplotlib, so it is offered only where matplotlib is installed
#: (looked up without importing it); ``human`` prints the ``ansi`` table.
HAVE_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None
RENDER_MODES = ("human", "ansi", "rgb_array") if HAVE_MATPLOTLIB else ("human", "ansi")


def check_keywords(kwargs: dict, face: str, extra: tuple[str, ...] = ()) -> None:
    """Reject unknown keywords with a 'did you mean' (a misspelling must not pass silently)."""
    allowed = CORE_KEYWORDS + extra
    for key in kwargs:
        if key not in allowed:
            raise TypeError(
                f"{face}: unknown keyword {key!r}{did_you_mean(key, allowed)}; "
                f"accepted keywords are {sorted(allowed)}"
            )


def check_render_mode(render_mode) -> None:
    if render_mode == "rgb_array" and not HAVE_MATPLOTLIB:
        raise ValueError("render_mode='rgb_array' draws with matplotlib, which is not installed: "
                         "pip install 'mg-envs[plot]', or use render_mode='ansi'")
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(
            f"render_mode={render_mode!r}{did_you_mean(str(render_mode), RENDER_MODES)}; "
            f"expected None or one of {RENDER_MODES}"
        )


def obs_dim(core: MicrogridCore | None = None) -> int:
    """Length of one agent's observation: OBS_DIM, or VF_OBS_DIM (OBS_DIM + 4) in the V+f task."""
    return VF_OBS_DIM if core is not None and core.vf else OBS_DIM


def act_dim(core: MicrogridCore | None = None) -> int:
    """Components of one agent's action: 1 (a_V), or 2 (a_V, a_omega) in the V+f task."""
    return 2 if core is not None and core.vf else 1


def agent_observation_space(core: MicrogridCore | None = None) -> spaces.Box:
    return spaces.Box(-OBS_CLIP, OBS_CLIP, (obs_dim(core),), np.float32)


def agent_action_space(core: MicrogridCore | None = None) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (act_dim(core),), np.float32)


def state_space(n_inv: int, core: MicrogridCore | None = None) -> spaces.Box:
    """The space of ``state()``: every agent's observation, concatenated, (OBS_DIM N,) float32
    ((VF_OBS_DIM N,) in the V+f task)."""
    return spaces.Box(-OBS_CLIP, OBS_CLIP, (n_inv * obs_dim(core),), np.float32)


def joint_names(core: MicrogridCore) -> tuple[str, ...]:
    """The names of the entries of a joint action (Gymnasium faces): the agents, or in the V+f task
    ``"<agent> a_V"``, ``"<agent> a_omega"`` per agent (the joint action interleaves them)."""
    if not core.vf:
        return core.agents
    return tuple(f"{a} {c}" for a in core.agents for c in ("a_V", "a_omega"))


#: Per-agent info keys and their types (the same on every reset and step, so RL libraries can
#: stack them): the physical signals of the inverter (float, SI units), the clipping flags,
#: three flags/counts whose text lives in the env's ``last_events()``, ``failure_reason()`` and
#: ``dropped_buses()``, and ``alive`` (False while the inverter is tripped).
INFO_KEYS = {"v": float, "p": float, "q": float, "omega": float, "u": float, "t": float,
             "clipped": bool, "clip_count": int, "event_fired": bool, "failed": bool, "n_dropped_buses": int,
             "alive": bool, "loading": float}
#: The V+f task's info keys: INFO_KEYS plus ``u_omega`` (rad/s), the frequency input applied.
VF_INFO_KEYS = {**INFO_KEYS, "u_omega": float}


def alive_rows(core: MicrogridCore) -> np.ndarray:
    """(n_envs, n_inv) bool: True where the inverter is connected (all True without faults)."""
    if core.faults is None:
        return np.ones((core.n_envs, core.n_inv), dtype=bool)
    return ~core.faults.tripped


def agent_infos(core: MicrogridCore, r: int, events, clipped) -> list[dict]:
    """The physical signals of every inverter of row ``r``: one fresh dict per inverter.

    ``events`` are the labels that fired (only their presence is reported, as ``event_fired``);
    ``clipped`` is (n_inv,) bool or None (nothing clipped, as after a reset).
    """
    v, p, q, om, u = (a[r].tolist() for a in (core.v, core.p, core.q, core.omega, core.u))
    loading = core.loading()[r].tolist()
    counts = core.clip_total[r].tolist()
    flags = [False] * core.n_inv if clipped is None else np.asarray(clipped, dtype=bool).tolist()
    t = core.time_s(r)
    fired = bool(events)
    failed = core.failure[r] is not None
    n_dropped = len(core.dropped[r])
    alive = [True] * core.n_inv if core.faults is None else (~core.faults.tripped[r]).tolist()
    out = [
        {"v": v[i], "p": p[i], "q": q[i], "omega": om[i], "u": u[i], "t": t, "clipped": flags[i],
         "clip_count": counts[i], "event_fired": fired, "failed": failed, "n_dropped_buses": n_dropped,
         "alive": alive[i], "loading": loading[i]}
        for i in range(core.n_inv)
    ]
    if core.vf:
        for info, uw in zip(out, core.u_omega[r].tolist()):
            info["u_omega"] = uw
    return out


def row_info(core: MicrogridCore, r: int, events, clipped) -> dict:
    """The physical signals of row ``r`` as arrays over inverters (Gymnasium face): the keys of
    :data:`INFO_KEYS`, ``v`` ... ``u``, ``clipped``, ``clip_count`` and ``alive`` as (n_inv,) arrays."""
    info = {
        "v": core.v[r].copy(),
        "p": core.p[r].copy(),
        "q": core.q[r].copy(),
        "omega": core.omega[r].copy(),
        "u": core.u[r].copy(),
        "t": core.time_s(r),
        "clipped": np.asarray(clipped, dtype=bool).copy(),
        "clip_count": core.clip_total[r].copy(),
        "event_fired": bool(events),
        "failed": core.failure[r] is not None,
        "n_dropped_buses": len(core.dropped[r]),
        "alive": alive_rows(core)[r].copy(),
        "loading": core.loading()[r].copy(),
    }
    if core.vf:
        info["u_omega"] = core.u_omega[r].copy()
    return info
