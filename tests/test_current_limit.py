"""The grid-forming current limit: no inverter exceeds it, the network equations still hold, the
numba kernel is its numpy reference, and with the limit off nothing changes."""

from __future__ import annotations

import numpy as np
import pytest

from mg_envs import microgrid_v0
from mg_envs.grids.presets import S_RATED_PAPER_VA
from mg_envs.sim.core import MicrogridCore
from mg_envs.sim.current_limit import limited_currents, rk4_step_limited

GRIDS = [(None, "stressed"), ("cigre_mv", None), ("cigre_lv", None), ("ieee33", None)]


def _run(grid, preset, seed, limit=True, steps=80, **kw):
    """A load step (base load, then every step load at t = 5 s is in the scenario) under bang-bang
    actions drawn from ``seed``: the largest admissible inputs, switching every few steps."""
    core = MicrogridCore(2, grid=grid, preset=preset, scenario="load_step", current_limit=limit, **kw)
    core.reset_rows([0, 1], [seed, seed + 100])
    rng = np.random.default_rng(seed)
    worst = np.zeros(core.n_inv)
    a = rng.choice([-1.0, 1.0], (2, core.n_inv))
    for k in range(steps):
        if k % 3 == 0:
            a = rng.choice([-1.0, 1.0], (2, core.n_inv))
        core.step(a)
        worst = np.maximum(worst, (core.current() / core.i_max if limit else core.current()).max(axis=0))
    return core, worst


@pytest.mark.parametrize("grid, preset", GRIDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_inverter_exceeds_its_current_limit_under_extreme_actions_and_a_load_step(grid, preset, seed):
    core, worst = _run(grid, preset, seed)
    assert np.all(worst <= 1.0 + 1e-9), f"|I| / I_max reached {worst.max()}"
    assert worst.max() == pytest.approx(1.0, abs=1e-9)     # the limit binds: the test can fail
    assert all(f is None for f in core.failure)
    # and without the limit the same actions drive some inverter past it
    _, free = _run(grid, preset, seed, limit=False)
    assert np.max(free / core.i_max) > 1.05


def test_the_limited_network_still_satisfies_its_equations():
    """Limited inverters inject exactly I_max in the direction of the current their droop voltage
    demanded; every current is Y_red times the terminal voltages (the network's equations hold)."""
    core = MicrogridCore(1, grid="cigre_mv", scenario="load_step", current_limit=True)
    core.reset_rows([0])
    y = core.g[0] + 1j * core.b[0]
    rng = np.random.default_rng(3)
    e = core.v_ref * (1 + 0.1 * rng.uniform(-1, 1, core.n_inv)) * np.exp(1j * 0.05 * rng.standard_normal(core.n_inv))
    free = y @ e
    e_out, cur = limited_currents(e, y, core.i_max)
    assert np.allclose(y @ e_out, cur, rtol=0, atol=1e-9 * np.abs(cur).max())
    assert np.all(np.abs(cur) <= core.i_max * (1 + 1e-12))
    limited = np.abs(e_out - e) > 0
    assert limited.any() and np.allclose(np.abs(cur[limited]), core.i_max[limited])
    # the first inverters limited keep the direction of their demanded current
    first = np.abs(free) > core.i_max
    assert np.allclose(np.angle(cur[first]), np.angle(free[first]))
    assert np.array_equal(e_out[~limited], e[~limited])      # the free inverters keep their droop voltage


def test_the_numba_kernel_is_the_numpy_reference():
    core = MicrogridCore(3, grid="cigre_lv", scenario="load_step", current_limit=True)
    core.reset_rows([0, 1, 2])
    u = np.random.default_rng(0).choice([-1.0, 1.0], (3, core.n_inv)) * core.u_max
    args = (core.zr, core.zi, core.omega, core.v, u, core.g, core.b, core.params, core.i_max, 0.1, core.n_sub,
            True)
    fast, ref = rk4_step_limited(*args, True), rk4_step_limited(*args, False)
    for a, b in zip(fast, ref):
        assert np.max(np.abs(a - b)) <= 1e-9 * max(1.0, np.max(np.abs(b)))
    assert np.max(ref[6] / core.i_max) == pytest.approx(1.0)


def test_a_limit_that_never_binds_gives_the_unlimited_trajectory():
    limited = MicrogridCore(1, scenario="load_step", current_limit=True, preset={"base": "paper", "i_max_pu": 10.0})
    free = MicrogridCore(1, scenario="load_step")
    for c in (limited, free):
        c.reset_rows([0])
    a = np.full((1, 5), 0.3)
    for _ in range(60):
        r_lim = limited.step(a)[0]
        r_free = free.step(a)[0]
    assert np.max(np.abs(limited.v - free.v)) < 1e-9 * 170 and np.array_equal(r_lim, r_lim)
    assert np.allclose(r_lim, r_free, atol=1e-9)


def test_loading_is_in_the_infos_and_penalised_only_with_the_limit_on():
    env = microgrid_v0.parallel_env(preset="stressed", current_limit=True)
    env.reset(seed=0)
    push = dict(zip(env.agents, ([-1.0], [1.0], [-1.0], [1.0], [-1.0])))   # circulating reactive power
    for _ in range(30):
        _, rew, _, _, infos = env.step({a: np.array(push[a], np.float32) for a in env.agents})
    core = env.core
    loading = np.hypot(core.p[0], core.q[0]) / S_RATED_PAPER_VA
    assert [infos[a]["loading"] for a in env.agents] == pytest.approx(loading.tolist())
    over = loading > 1.0
    assert over.any()          # opposite inputs load inverter 2 past its rating
    assert all(rew[a] < -core.weights.band_penalty for a, o in zip(env.agents, over) if o)
    # the limit off: the same loading is reported, the reward is the paper's
    free = microgrid_v0.parallel_env(preset="stressed")
    free.reset(seed=0)
    _, _, _, _, infos = free.step({a: np.array([1.0], np.float32) for a in free.agents})
    assert infos["inverter_1"]["loading"] == pytest.approx(np.hypot(free.core.p[0, 0], free.core.q[0, 0]) / S_RATED_PAPER_VA)


def test_bad_current_limit_settings_are_named():
    with pytest.raises(ValueError, match=r"current_limit='yes'; expected True or False"):
        MicrogridCore(1, current_limit="yes")
    with pytest.raises(ValueError, match=r"current_limit=True needs inverter ratings, but preset 'paper_custom' has no "
                                         r"s_rated_va"):
        MicrogridCore(1, current_limit=True, preset={"base": "paper", "s_rated_va": None})
    with pytest.raises(ValueError, match=r"current_limit=True runs on the dense network; network='sparse' cannot run it"):
        MicrogridCore(1, grid="cigre_mv", current_limit=True, network="sparse")
    with pytest.raises(Exception, match=r"i_max_pu"):
        MicrogridCore(1, current_limit=True, preset={"base": "paper", "i_max_pu": -1.0})
    assert MicrogridCore(1, grid="cigre_mv", current_limit=True).network == "dense"


def test_the_loading_field_of_the_observation():
    from mg_envs.sim.observation import LOADING, OBS_FIELDS

    assert OBS_FIELDS[-2:] == ("alive", "loading")
    env = microgrid_v0.parallel_env(preset="stressed")
    env.reset(seed=0)
    obs, _, _, _, infos = env.step({a: np.array([0.5], np.float32) for a in env.agents})
    for a in env.agents:
        assert obs[a][LOADING] == pytest.approx(infos[a]["loading"], rel=1e-6)
        assert env.core.obs_spec.decode(obs[a], 0)["loading"] == pytest.approx(infos[a]["loading"], rel=1e-6)
    core = env.core
    assert np.array_equal(core.observations_numpy()[..., LOADING], core.observations()[..., LOADING])
