"""The identification data (paper section 4.2) and the Koopman models fitted on it.

Model quality of the shipped bundles (held-out windows at T_s = 0.1 s, the figures of
docs/baselines.md): paper preset, one-step RMSE of V_i 0.013-0.050 V with the paper's basis plus
a constant, 2.5-7.1 V with the paper's basis alone; spectral radius 1 (to 7e-16) and
1.0018-1.0023. Stressed preset (excited with +-10 V), paper basis plus a constant: 0.15-0.87 V.

The paper's own fit (appendix: A_1, C_1 of inverter 1 at the data's 1 ms) is reproduced by
``method="pinv"``: C_1 = [2/3, 1/3, 1/3, 0] exactly, A_1 within 0.006 of the printed matrix.
"""

from __future__ import annotations

import numpy as np
import pytest

from baselines.edmd import one_step_error, snapshot_pairs
from baselines.identification import collect_identification_data
from baselines.koopman import EXCITATION_V, fit_models, identify, load_bundle
from mg_envs.grids.presets import V_REF_PAPER_V

HOLD_SAMPLES = 1700  # 1.7 s at 1 ms


@pytest.fixture(scope="module")
def small():
    return collect_identification_data("paper", seed=7, n_windows=3)


@pytest.fixture(scope="module")
def full_data():
    """The full data sets that the shipped bundles were fitted on (seed 0, 20 windows)."""
    return {p: collect_identification_data(p, seed=0, amplitude_v=EXCITATION_V[p]) for p in ("paper", "stressed")}


# --- the data ---------------------------------------------------------------------------------

def test_windows_are_10_s_at_1_ms(small):
    assert small.dt_s == 0.001
    assert small.v.shape == (3, 10_001, 5) and small.vbar.shape == (3, 10_001, 5)
    assert small.u.shape == (3, 10_000, 5)
    assert np.isfinite(small.v).all()


def test_initial_voltages_are_drawn_in_0_to_v_ref(small, full_data):
    for data in (small, full_data["paper"]):
        v0 = data.v[:, 0]
        assert np.all((v0 >= 0.0) & (v0 <= V_REF_PAPER_V))
    v0 = full_data["paper"].v[:, 0].ravel()  # 100 draws: they spread over the range
    assert v0.min() < 0.1 * V_REF_PAPER_V and v0.max() > 0.9 * V_REF_PAPER_V


def test_inputs_are_piecewise_constant_held_1_7_s_within_1_v(small):
    u = small.u
    assert np.all(np.abs(u) <= 1.0)
    changes = np.flatnonzero(np.any(np.diff(u, axis=1) != 0, axis=(0, 2))) + 1
    np.testing.assert_array_equal(changes, np.arange(HOLD_SAMPLES, 10_000, HOLD_SAMPLES))
    levels = u[:, ::HOLD_SAMPLES]  # (3, 6, 5) independent draws
    assert np.all(np.diff(levels, axis=1) != 0)
    assert levels.min() < -0.5 and levels.max() > 0.5


def test_the_stressed_excitation_is_wider():
    data = collect_identification_data("stressed", seed=0, n_windows=2, amplitude_v=10.0)
    assert np.abs(data.u).max() <= 10.0 and np.abs(data.u).max() > 5.0
    with pytest.raises(ValueError, match=r"amplitude_v=-1.0: expected a positive voltage"):
        collect_identification_data("paper", n_windows=2, amplitude_v=-1.0)
    with pytest.raises(ValueError, match=r"n_windows=1: expected at least 2"):
        collect_identification_data("paper", n_windows=1)


def test_vbar_is_the_mean_of_the_communication_neighbours(small):
    adj = small.adjacency
    expected = small.v @ adj.T / adj.sum(axis=1)
    np.testing.assert_allclose(small.vbar, expected, rtol=1e-12)
    assert adj[0].tolist() == [0, 1, 0, 1, 0]  # L1: inverter_1 talks to 2 and 4


def test_the_data_are_reproducible_with_the_seed(small):
    again = collect_identification_data("paper", seed=7, n_windows=3)
    np.testing.assert_array_equal(again.v, small.v)
    np.testing.assert_array_equal(again.u, small.u)
    other = collect_identification_data("paper", seed=8, n_windows=3)
    assert not np.array_equal(other.u, small.u)
    assert not np.array_equal(other.v[:, 0], small.v[:, 0])


def test_resample_keeps_every_100th_sample(small):
    r = small.resample(0.1)
    assert r.dt_s == 0.1
    np.testing.assert_array_equal(r.v, small.v[:, ::100])
    np.testing.assert_array_equal(r.vbar, small.vbar[:, ::100])
    np.testing.assert_array_equal(r.u, small.u[:, ::100])
    assert r.v.shape == (3, 101, 5) and r.u.shape == (3, 100, 5)
    # 1.7 s is 17 periods of 0.1 s: the input is constant over every resampled interval
    np.testing.assert_array_equal(small.u.reshape(3, 100, 100, 5), np.broadcast_to(r.u[:, :, None], (3, 100, 100, 5)))
    with pytest.raises(ValueError, match=r"dt_s=0.0015 is not an integer multiple of the sampling period 0.001"):
        small.resample(0.0015)


def test_split_keeps_whole_windows(full_data):
    data = full_data["paper"].resample(0.1)
    fit, val = data.split(0.25)
    assert (fit.n_windows, val.n_windows) == (15, 5)
    np.testing.assert_array_equal(fit.v, data.v[:15])
    np.testing.assert_array_equal(val.v, data.v[15:])
    np.testing.assert_array_equal(val.u, data.u[15:])
    assert fit.v.shape[1] == val.v.shape[1] == 101


# --- the models -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fresh(full_data):
    out = {(p, "paper+const"): identify(p, "paper+const", seed=0, data=full_data[p]) for p in full_data}
    out["paper", "paper"] = identify("paper", "paper", seed=0, data=full_data["paper"])
    return out


def held_out_rmse(bundle, data) -> np.ndarray:
    _, val = data.resample(0.1).split(0.25)
    rmse = []
    for i, model in enumerate(bundle.models):
        X, U, Y = snapshot_pairs(*val.local(i))
        err = one_step_error(model, X, U, Y).abs_error[:, 0]
        rmse.append(np.sqrt(np.mean(err**2)))
    return np.array(rmse)


def test_paper_plus_constant_models_are_stable_and_accurate_one_step_ahead(fresh, full_data):
    bundle = fresh["paper", "paper+const"]
    radii = np.array([m.spectral_radius() for m in bundle.models])
    assert np.all(radii <= 1 + 1e-6), radii
    rmse = held_out_rmse(bundle, full_data["paper"])
    assert np.all(rmse < 0.1), rmse  # measured 0.013-0.050 V
    mean_pct_at_0_5_s = [inv["multi_step_mean_rel_pct"][-1] for inv in bundle.validation["inverters"]]
    assert max(mean_pct_at_0_5_s) < 1.0  # the paper: below 1 % over the first 0.5 s (measured <= 0.016 %)


def test_the_constant_term_is_what_makes_the_models_accurate(fresh, full_data):
    with_const = held_out_rmse(fresh["paper", "paper+const"], full_data["paper"])
    paper_only = held_out_rmse(fresh["paper", "paper"], full_data["paper"])
    assert np.all(paper_only > 20 * with_const), (paper_only, with_const)
    radii = [m.spectral_radius() for m in fresh["paper", "paper"].models]
    assert all(1.0 < r < 1.01 for r in radii), radii  # slightly unstable: reported in docs/baselines.md


#: The paper's appendix: A_1 of inverter 1 on [V_i, V_j, V_i - V_j, (V_i - V_j)^2], printed to 4 decimals.
PAPER_A_1 = np.array([[0.6628, 0.3372, 0.3256, 0.0001], [0.3334, 0.6666, -0.3332, -0.0000],
                      [0.3294, -0.3294, 0.6588, 0.0002], [0.0017, -0.0016, 0.0033, 0.9780]])


def test_the_plain_pseudo_inverse_at_1_ms_reproduces_the_papers_appendix(full_data):
    """The paper's fit: its basis, the unscaled minimum-norm pseudo-inverse, the 1 ms data."""
    fit, _ = full_data["paper"].split(0.25)
    assert fit.dt_s == 0.001
    models = fit_models(fit, "paper", method="pinv")
    dependency = np.array([1.0, -1.0, -1.0, 0.0])  # V_i - V_j is the difference of the first two
    np.testing.assert_allclose(PAPER_A_1 @ dependency, 0.0, atol=2e-4)  # the paper's A_1 is orthogonal to it
    for model in models:
        np.testing.assert_allclose(model.C_[0], [2 / 3, 1 / 3, 1 / 3, 0.0], atol=1e-9)  # the appendix's C_1
        np.testing.assert_allclose(model.A_ @ dependency, 0.0, atol=1e-9)
        np.testing.assert_allclose(model.A_[2], model.A_[0] - model.A_[1], atol=1e-9)  # Psi_3 = Psi_1 - Psi_2
        moduli = np.abs(model.eigenvalues())
        assert moduli[-1] < 1e-9 and np.all(moduli[:-1] > 0.95), moduli  # one zero, the rest close to one
    np.testing.assert_allclose(models[0].A_, PAPER_A_1, atol=0.01)  # measured within 0.0056
    # the default (column-scaled) fit is another solution with the same eigenvalues
    scaled = fit_models(fit, "paper")
    assert abs(scaled[0].C_[0, 0] - 2 / 3) > 0.1
    np.testing.assert_allclose(np.sort_complex(scaled[0].eigenvalues()), np.sort_complex(models[0].eigenvalues()),
                               atol=1e-9)


def test_stressed_models_are_stable(fresh, full_data):
    bundle = fresh["stressed", "paper+const"]
    assert all(m.spectral_radius() <= 1 + 1e-6 for m in bundle.models)
    assert np.all(held_out_rmse(bundle, full_data["stressed"]) < 1.0)  # measured 0.15-0.87 V


@pytest.mark.parametrize("preset, observables", [("paper", "paper+const"), ("stressed", "paper+const"),
                                                 ("paper", "paper")])
def test_the_shipped_bundles_are_what_the_documented_command_fits(fresh, preset, observables):
    """``python -m baselines.koopman`` (seed 0) regenerates the shipped files."""
    shipped, again = load_bundle(preset, observables), fresh[preset, observables]
    assert (shipped.preset, shipped.observables, shipped.seed, shipped.n_windows) == (preset, observables, 0, 20)
    assert shipped.excitation_v == EXCITATION_V[preset] and shipped.control_period_s == 0.1
    for a, b in zip(shipped.models, again.models, strict=True):
        for key in ("A_", "B_", "C_"):
            np.testing.assert_allclose(getattr(a, key), getattr(b, key), rtol=0, atol=1e-8)
    for a, b in zip(shipped.validation["inverters"], again.validation["inverters"], strict=True):
        assert a["one_step_rmse_v"] == pytest.approx(b["one_step_rmse_v"], rel=1e-6)
        assert a["spectral_radius"] == pytest.approx(b["spectral_radius"], rel=1e-9)


def test_eigenvalue_classes_report_modes_outside_the_unit_circle():
    from baselines.reports.paper_models import classify_eigenvalues
    from baselines.reports.settings import EIG_UNIT_TOL

    ours_1_ms = classify_eigenvalues(np.array([1.000025, 0.9895, 0.9791, 0.0]))  # the paper basis at 1 ms
    assert (ours_1_ms["n_outside"], ours_1_ms["n_at_one"], ours_1_ms["n_near_one"], ours_1_ms["n_zero"]) == (1, 0, 2, 1)
    with_constant = classify_eigenvalues(np.array([1.0 + 7e-16, 0.37, 0.0]))  # rounding is not "outside"
    assert (with_constant["n_outside"], with_constant["n_at_one"]) == (0, 1)
    just_outside = classify_eigenvalues(np.array([1.0 + 2 * EIG_UNIT_TOL]))
    assert (just_outside["n_outside"], just_outside["n_at_one"]) == (1, 0)
    paper = classify_eigenvalues(np.linalg.eigvals(PAPER_A_1))  # its claim: a zero, two close to one, one at one
    assert (paper["n_zero"], paper["n_near_one"], paper["n_at_one"], paper["n_outside"]) == (1, 2, 1, 0)
