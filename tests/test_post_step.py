"""The numba post-step kernel (observation, reward, failure in one pass) against its numpy twin."""

import numpy as np
import pytest

from mg_envs.sim.core import MicrogridCore
from mg_envs.sim.physics import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")


def _scrambled_core(rows: int, seed: int, scenario="random", input_term="delta_u") -> MicrogridCore:
    core = MicrogridCore(rows, scenario=scenario, preset="stressed", reward_weights={"input_term": input_term})
    core.reset_rows(np.arange(rows), [seed + r for r in range(rows)])
    rng = np.random.default_rng(seed)
    for _ in range(3):
        core.step(rng.uniform(-1, 1, (rows, core.n_inv)))
    core.v *= rng.uniform(0.9, 1.1, core.v.shape)
    core.p += rng.normal(0, 500, core.p.shape)
    core.q += rng.normal(0, 500, core.q.shape)
    core.v[0, 1] = np.nan                # a diverged row
    core.v[1, 2] = 0.3 * core.v_ref[2]   # a collapsed row
    core.omega[2, 0] = 1e9               # an observation beyond the clip
    return core


@pytest.mark.parametrize("input_term", ["delta_u", "u"])
def test_kernel_and_numpy_give_the_same_observation_reward_and_failures(input_term):
    core = _scrambled_core(40, seed=3, input_term=input_term)
    obs, rew, lv, bad = core._post_step_numba()
    ref_obs = core.observations_numpy()
    np.testing.assert_allclose(obs, ref_obs, rtol=1e-6, atol=1e-6)
    assert np.isfinite(obs).all() and np.abs(obs).max() <= 100.0
    assert obs[2, 0, 3] == 100.0                      # omega clipped, not overflowed
    from mg_envs.sim.reward import reward

    ref_lv = np.einsum("bij,bj->bi", core.lap, core.v)
    ref_rew = reward(core.v, core.u, core.u_prev, ref_lv, core.v_ref, core.weights)
    ref_rew = np.where(np.isfinite(ref_rew), ref_rew, -1e6)
    np.testing.assert_allclose(rew, ref_rew, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lv[1:], ref_lv[1:], rtol=1e-12, atol=1e-9)
    terminated, reasons = core.failures()
    np.testing.assert_array_equal(bad != 0, terminated)
    assert bad[0] == 1 and "non-finite" in reasons[0]
    assert bad[1] == 2 and "inverter_3" in reasons[1] and "outside 0.5-1.5 x V_ref" in reasons[1]
    assert core._reasons(bad) == reasons


def test_numpy_backend_episode_matches_the_numba_backend():
    def run(backend):
        core = MicrogridCore(3, scenario="random", preset="paper", backend=backend)
        core.reset_rows(np.arange(3), [5, 6, 7])
        acts = np.random.default_rng(0).uniform(-1.2, 1.2, (30, 3, core.n_inv))
        out = []
        for a in acts:
            rew, term, trunc, _, _ = core.step(a)
            out.append((core.observations().copy(), rew.copy(), term.copy()))
        return out

    for (o1, r1, t1), (o2, r2, t2) in zip(run("numba"), run("numpy")):
        np.testing.assert_allclose(o1, o2, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(r1, r2, rtol=1e-7, atol=1e-7)
        np.testing.assert_array_equal(t1, t2)
