"""Rendering shared by the faces: an ANSI table and an RGB plot of the voltages."""

from __future__ import annotations

import numpy as np


def ansi_table(core, row: int = 0) -> str:
    """A text table of every inverter's voltage, powers, frequency and input for one row."""
    t = core.time_s(row)
    lines = [
        f"t = {t:7.3f} s   scenario {core.compiled[row].scenario.name if core.compiled[row] else '-'}"
        f"   preset {core.preset.name}   physics {core.physics}",
        f"{'agent':<12}{'V (V)':>10}{'dV (%)':>9}{'P (W)':>10}{'Q (var)':>10}{'omega':>9}{'u (V)':>8}",
    ]
    for i, name in enumerate(core.agents):
        v = core.v[row, i]
        lines.append(
            f"{name:<12}{v:10.3f}{(v / core.v_ref[i] - 1) * 100:9.3f}{core.p[row, i]:10.1f}"
            f"{core.q[row, i]:10.1f}{core.omega[row, i]:9.4f}{core.u[row, i]:8.3f}"
        )
    if core.failure[row]:
        lines.append(f"failure: {core.failure[row]}")
    return "\n".join(lines) + "\n"


def rgb_plot(core, history: list[tuple[float, np.ndarray]], row: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 plot of the voltages so far (matplotlib imported only here)."""
    try:
        from matplotlib.figure import Figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError(
            "render_mode='rgb_array' needs matplotlib: pip install 'mg-envs[plot]'"
        ) from exc
    fig = Figure(figsize=(6.4, 3.6), dpi=80)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if history:
        t = np.array([h[0] for h in history])
        v = np.array([h[1] for h in history])
        for i, name in enumerate(core.agents):
            ax.plot(t, v[:, i], label=name)
    v_ref = float(core.v_ref[0])
    ax.axhline(v_ref, color="k", lw=0.8, ls="--", label="V_ref")
    ax.axhspan(0.95 * v_ref, 1.05 * v_ref, color="0.9", zorder=-1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("V (V)")
    ax.legend(fontsize=7, ncol=3, loc="lower right")
    fig.tight_layout()
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return image


def render_face(core, render_mode, history):
    """``render()`` of a face over ``core``: the text table (returned for ``"ansi"``, printed for
    ``"human"``), the plot of ``history`` for ``"rgb_array"``; a warning and None without a mode."""
    import gymnasium
    from gymnasium.error import ResetNeeded

    if render_mode is None:
        gymnasium.logger.warn("render() called without a render_mode; pass render_mode='ansi', 'human' or 'rgb_array'")
        return None
    if core.compiled[0] is None:
        raise ResetNeeded("call reset() before render()")
    if render_mode == "rgb_array":
        return rgb_plot(core, history)
    text = ansi_table(core)
    if render_mode == "human":
        print(text, end="")
        return None
    return text
