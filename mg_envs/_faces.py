"""Helpers shared by the three env faces: keyword checking, spaces and per-agent infos."""

from __future__ import annotations

import inspect

import numpy as np
from gymnasium import spaces

from mg_envs.core import MicrogridCore
from mg_envs.errors import did_you_mean
from mg_envs.observation import OBS_CLIP, OBS_DIM

#: The keywords every face accepts (those of :class:`MicrogridCore`, plus ``render_mode``).
CORE_KEYWORDS = tuple(
    name for name, p in inspect.signature(MicrogridCore.__init__).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY
)
RENDER_MODES = ("human", "ansi", "rgb_array")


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
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(
            f"render_mode={render_mode!r}{did_you_mean(str(render_mode), RENDER_MODES)}; "
            f"expected None or one of {RENDER_MODES}"
        )


def agent_observation_space() -> spaces.Box:
    return spaces.Box(-OBS_CLIP, OBS_CLIP, (OBS_DIM,), np.float32)


def agent_action_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (1,), np.float32)


def agent_info(core: MicrogridCore, r: int, i: int, events, clipped: bool, dropped) -> dict:
    """The physical signals of inverter ``i`` of row ``r`` (fresh dict every call)."""
    return {
        "v": float(core.v[r, i]),
        "p": float(core.p[r, i]),
        "q": float(core.q[r, i]),
        "omega": float(core.omega[r, i]),
        "u": float(core.u[r, i]),
        "t": core.time_s(r),
        "events": list(events),
        "clipped": bool(clipped),
        "clip_count": int(core.clip_total[r, i]),
        "failure": core.failure[r],
        "dropped_buses": list(dropped),
    }


def row_info(core: MicrogridCore, r: int, events, clipped) -> dict:
    """The physical signals of row ``r`` as arrays over inverters (Gymnasium faces)."""
    return {
        "v": core.v[r].copy(),
        "p": core.p[r].copy(),
        "q": core.q[r].copy(),
        "omega": core.omega[r].copy(),
        "u": core.u[r].copy(),
        "t": core.time_s(r),
        "events": list(events),
        "clipped": np.asarray(clipped, dtype=bool).copy(),
        "clip_count": core.clip_total[r].copy(),
        "failure": core.failure[r],
        "dropped_buses": list(core.dropped[r]),
    }
