"""Property-based tests: every input file and keyword is either accepted and simulated with
finite observations, or rejected with the package's own error naming the field.

Each property mutates one shipped file (or keyword set) at a place hypothesis picks, with a
value hypothesis picks from every JSON type (huge, tiny and non-finite numbers included).
Budgets are fixed and derandomized so CI runs the same examples every time, in a few seconds.
"""

from __future__ import annotations

import copy
import json
import math
from importlib import resources

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from baselines.edmd import ModelFormatError
from baselines.koopman import KoopmanBundle, load_bundle
from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import GridError, PresetError, ScenarioError
from mg_envs.grids.grid_io import grid_from_dict, grid_to_dict, load_grid
from mg_envs.grids.presets import FIELD_RANGES, get_preset
from mg_envs.sim.reward import RewardWeights
from mg_envs.scenarios import scenario_from_dict, scenario_path
from mg_envs.scenarios.schedule import compile_scenario
from mg_envs.scenarios.sampling import sample_scenario

BUDGET = settings(max_examples=250, deadline=None, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SMALL_BUDGET = settings(max_examples=50, deadline=None, derandomize=True, database=None,
                        suppress_health_check=[HealthCheck.too_slow])

class Tally:
    """Outcomes of a property's examples: a property that refuses every input must not pass, so
    each one counts what it accepted (and ran) and requires a share of its examples."""

    def __init__(self) -> None:
        self.accepted = 0
        self.refused = 0

    def require(self, minimum: int) -> None:
        assert self.accepted >= minimum, (f"only {self.accepted} of {self.accepted + self.refused} examples were "
                                          f"accepted; a property that refuses everything proves nothing")


NUMBERS = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, 1, -1, 10**400, -(10**400), 2**63, 2**31]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-308, 1e308, -1e308, 0.5, 1.5, -0.5, math.nan, math.inf]),
)
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=6),
                    st.sampled_from(["base", "step", "off", "L1", "B4", "flat", "uniform", "load", "comm"]))
JSON = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=4), inner, max_size=3)), max_leaves=6)


def near(value):
    """Values close to ``value`` (the original at a place), so that a mutation is often valid: a
    number moved within a factor 2 (an integer by at most 2), a flag flipped, anything else kept."""
    if isinstance(value, bool):
        return st.booleans()
    if isinstance(value, int):
        return st.integers(max(0, value - 2), value + 2)
    if isinstance(value, float):
        return st.floats(0.5 * value, 2.0 * value) if value > 0 else st.floats(-1.0, 1.0)
    return st.just(copy.deepcopy(value))


def mutation(data, original, wild):
    """Half of the draws near the original (often valid), half from ``wild`` (any value)."""
    return data.draw(near(original)) if data.draw(st.booleans()) else data.draw(wild)


def _paths(obj, prefix=()):
    """Every place in a JSON structure (the root excluded), as key/index tuples."""
    out = []
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list):
        items = enumerate(obj)
    else:
        return out
    for key, value in items:
        out.append(prefix + (key,))
        out.extend(_paths(value, prefix + (key,)))
    return out


def _mutated(base, path, value):
    data = copy.deepcopy(base)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


def _shipped_scenario(name: str) -> dict:
    return json.loads(scenario_path(name).read_text())


PAPER_GRID = load_grid(None)
PAPER = get_preset("paper")


def _compile(data: dict) -> None:
    scenario = scenario_from_dict(data, "fuzzed")
    compiled = compile_scenario(scenario, PAPER_GRID, PAPER)
    assert compiled.n_steps >= 1
    if scenario.random is not None:
        for seed in range(3):
            drawn = compile_scenario(sample_scenario(scenario, PAPER_GRID, np.random.default_rng(seed)),
                                     PAPER_GRID, PAPER)
            assert np.isfinite(drawn.initial.load_p_w).all() and np.isfinite(drawn.initial.load_q_var).all()


# --------------------------------------------------------------------------- scenario files
@pytest.mark.parametrize("name", ["load_step", "random_train", "identification", "comm_change", "line_switch",
                                  "faults/link_loss", "faults/trip", "faults/random_train"])
def test_a_mutated_scenario_file_compiles_or_names_the_field(name):
    base = _shipped_scenario(name)
    places = _paths(base)
    tally = Tally()

    @BUDGET
    @given(path=st.sampled_from(places), data=st.data())
    def check(path, data):
        value = mutation(data, _get(base, path), JSON)
        try:
            _compile(_mutated(base, path, value))
        except ScenarioError as exc:
            assert str(exc).startswith("fuzzed: ") or "scenario" in str(exc)
            tally.refused += 1
        else:
            tally.accepted += 1

    check()
    tally.require(15)


@SMALL_BUDGET
@given(extra=st.dictionaries(st.sampled_from(["initial", "events", "random", "excitation", "controller"]), JSON,
                             min_size=1, max_size=2))
def test_scenario_sections_of_any_type_compile_or_are_named(extra):
    data = {**_shipped_scenario("random_train"), **extra}
    try:
        _compile(data)
    except ScenarioError as exc:
        assert any(key in str(exc) for key in extra) or "kind" in str(exc)


@SMALL_BUDGET
@given(events=st.lists(st.tuples(st.integers(0, 99), st.sampled_from(["load", "line", "comm", "link"]),
                                 st.integers(0, 10**6)), max_size=6),
       scale=st.floats(0.0, 3.0), p_w=st.floats(0.0, 5e3), voltage=st.tuples(st.floats(0.9, 1.0), st.floats(1.0, 1.1)))
def test_every_valid_scenario_is_accepted_and_runs_finitely(events, scale, p_w, voltage):
    """Valid values, drawn across their ranges, are never refused: each scenario compiles and runs."""
    grid = PAPER_GRID
    rng = np.random.default_rng(len(events))
    out = []
    for k, kind, pick in events:
        ev = {"t_s": round(k * 0.1, 10), "kind": kind}
        if kind == "load":
            buses = sorted({int(b) for b in rng.choice(np.arange(1, 15), size=1 + pick % 4, replace=False)})
            ev.update(buses=buses, level=[{"scale": scale}, {"p_w": p_w, "q_var": 0.3 * p_w}, "off", "base", "step"][pick % 5])
        elif kind == "line":
            ev.update(lines=[grid.lines[pick % grid.n_lines].name], status=["open", "closed"][pick % 2])
        elif kind == "comm":
            a = 1 + pick % 5
            ev.update(edges=[[a, 1 + (a % 5)], [1 + (a + 1) % 5, 1 + (a + 2) % 5]][: 1 + pick % 2]) if pick % 3 else \
                ev.update(graph=["L1", "L2"][pick % 2])
        else:
            a = 1 + pick % 5
            ev.update(edges=[[1 + a % 5, a]], status=["down", "up"][pick % 2])
        out.append(ev)
    data = {"name": "valid", "duration_s": 10.0, "events": out,
            "initial": {"loads": {"default": {"scale": scale}}, "voltage": {"kind": "uniform", "low_frac": voltage[0],
                                                                             "high_frac": voltage[1]}}}
    core = MicrogridCore(1, scenario=scenario_from_dict(data, "valid"), max_cycles=100)
    _run_finite(core, steps=100)


@SMALL_BUDGET
@given(scale=st.tuples(st.floats(0, 1e3), st.floats(0, 1e3)).map(sorted),
       n_events=st.tuples(st.integers(0, 20), st.integers(0, 20)).map(sorted),
       times=st.tuples(st.floats(0, 10), st.floats(0, 10)).map(sorted),
       probs=st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)))
def test_every_valid_random_spec_draws_scenarios_that_compile(scale, n_events, times, probs):
    data = _shipped_scenario("random_train")
    data["random"].update(load_scale=list(scale), step_scale=list(scale), n_events=list(n_events),
                          event_time_s=list(times), load_off_prob=probs[0], random_graph_prob=probs[1],
                          load_event_off_prob=probs[2])
    _compile(data)


# --------------------------------------------------------------------------- grid files
@pytest.mark.parametrize("name", ["small6", "ieee14_paper"])
def test_a_mutated_grid_file_loads_or_names_the_field(name):
    base = json.loads((resources.files("mg_envs") / "data" / "grids" / f"{name}.json").read_text())
    places = _paths(base)
    tally = Tally()

    @BUDGET
    @given(path=st.sampled_from(places), draw=st.data())
    def check(path, draw):
        data = _mutated(base, path, mutation(draw, _get(base, path), JSON))
        try:
            grid = grid_from_dict(data, "fuzzed grid")
        except GridError as exc:
            assert str(exc).startswith("fuzzed grid: ")
            tally.refused += 1
        else:
            tally.accepted += 1
            # what was accepted is what the file says: it writes back to the same numbers
            again = grid_to_dict(grid)
            assert again["n_buses"] == data["n_buses"] and again["inverter_buses"] == data["inverter_buses"]
            assert [ln["l_mh"] for ln in again["lines"]] == [ln["l_mh"] for ln in data["lines"]]

    check()
    tally.require(15)


@SMALL_BUDGET
@given(l_mh=st.lists(st.floats(1e-3, 1e3), min_size=7, max_size=7), r_ohm=st.lists(st.floats(0.0, 10.0), min_size=7,
                                                                                   max_size=7),
       inverters=st.lists(st.integers(1, 6), min_size=1, max_size=6, unique=True), f0_hz=st.floats(10.0, 400.0),
       reverse=st.booleans())
def test_every_valid_grid_file_is_accepted_and_runs_finitely(l_mh, r_ohm, inverters, f0_hz, reverse):
    data = json.loads((resources.files("mg_envs") / "data" / "grids" / "small6.json").read_text())
    for ln, x, r in zip(data["lines"], l_mh, r_ohm):
        ln.update(l_mh=x, r_ohm=r)
        if reverse:
            ln["from_bus"], ln["to_bus"] = ln["to_bus"], ln["from_bus"]
    n = len(inverters)
    data.update(inverter_buses=inverters, f0_hz=f0_hz,
                comm_graphs={"chain": [[k + 1, k] if reverse else [k, k + 1] for k in range(1, n)]},
                default_comm_graph="chain")
    grid = grid_from_dict(data, "valid grid")
    assert grid.inverter_buses == tuple(inverters) and [ln.l_mh for ln in grid.lines] == l_mh
    try:
        core = MicrogridCore(1, grid=grid, scenario="random_train", max_cycles=5)
    except ValueError as exc:  # a valid grid may still be too stiff for a bounded step: named
        assert "too stiff" in str(exc)
        return
    _run_finite(core, steps=5)


# --------------------------------------------------------------------------- keywords
PRESET_FIELDS = sorted(FIELD_RANGES)


@BUDGET
@given(field=st.sampled_from(PRESET_FIELDS), value=JSON)
def test_any_preset_override_is_a_preset_or_names_the_field(field, value):
    try:
        preset = get_preset({"base": "paper", field: value})
    except PresetError as exc:
        assert field in str(exc)
    else:
        assert getattr(preset, field) == (tuple(value) if isinstance(value, list) else value)
        for name, (low, high, _) in FIELD_RANGES.items():
            if name == "s_rated_va" and preset.s_rated_va is None:   # None: an unrated preset
                continue
            values = np.atleast_1d(np.asarray(getattr(preset, name), dtype=float))
            assert np.all((values >= low) & (values <= high)), name


@SMALL_BUDGET
@given(field=st.sampled_from(PRESET_FIELDS), frac=st.floats(0, 1), per_inverter=st.booleans())
def test_every_preset_value_in_its_range_is_accepted(field, frac, per_inverter):
    low, high, _ = FIELD_RANGES[field]
    value = float(low + (high - low) * frac) if field != "u_max_frac" else max(1e-9, frac)
    if per_inverter and field in ("p_ref_w", "q_ref_var", "m_rad_s_per_w", "n_v_per_var", "v_ref_v", "tau_s"):
        value = [value] * 5
    preset = get_preset({"base": "paper", field: value})
    assert getattr(preset, field) == (tuple(value) if isinstance(value, list) else value)


@BUDGET
@given(field=st.sampled_from(["q", "r", "s", "band_penalty", "band_frac", "cost_scale_v2", "input_term"]),
       value=JSON)
def test_any_reward_weight_is_accepted_finite_or_named(field, value):
    try:
        weights = RewardWeights.from_any({field: value})
    except ValueError as exc:
        assert f"reward_weights.{field}" in str(exc)
    else:
        assert all(math.isfinite(getattr(weights, k)) for k in ("q", "r", "s", "band_penalty", "cost_scale_v2"))
        assert getattr(weights, field) == value


@SMALL_BUDGET
@given(q=st.floats(0, 1e3), r=st.floats(0, 1e3), s=st.floats(0, 1e3), band_penalty=st.floats(0, 1e3),
       input_term=st.sampled_from(["u", "delta_u"]))
def test_every_valid_set_of_reward_weights_is_accepted_and_rewards_finitely(q, r, s, band_penalty, input_term):
    weights = {"q": q, "r": r, "s": s, "band_penalty": band_penalty, "input_term": input_term}
    assert RewardWeights.from_any(weights).q == q
    core = MicrogridCore(1, reward_weights=weights, max_cycles=3)
    core.reset_row(0, seed=0)
    rew, *_ = core.step(np.full((1, 5), 0.5))
    assert np.isfinite(rew).all() and (rew <= 0).all()


def _run_finite(core: MicrogridCore, steps: int = 3) -> None:
    core.reset_rows(np.arange(core.n_envs), [0] * core.n_envs)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, core.n_envs, core.n_inv))
    for a in actions:
        core.step(a)
    assert np.isfinite(core.observations()).all()


@SMALL_BUDGET
@given(field=st.sampled_from(PRESET_FIELDS), frac=st.floats(0, 1))
def test_a_preset_anywhere_in_its_range_simulates_finitely_or_is_refused_as_too_stiff(field, frac):
    low, high, _ = FIELD_RANGES[field]
    # log-uniform across the range where it spans decades, uniform otherwise
    if low > 0 and high / low > 100:
        value = float(low * (high / low) ** frac)
    else:
        value = float(low + (high - low) * frac)
    if field == "u_max_frac":
        value = max(value, 1e-6)
    try:
        core = MicrogridCore(1, grid="small6", scenario="random_train", preset={field: value}, max_cycles=5)
    except ValueError as exc:
        assert "too stiff" in str(exc) and "tau_s" in str(exc)
        assert field in ("tau_s", "m_rad_s_per_w", "n_v_per_var", "base_load_p_w", "base_load_q_var", "q_ref_var",
                         "p_ref_w", "step_load_p_w", "step_load_q_var", "v_ref_v")  # what can make it stiff
        return
    _run_finite(core)


@SMALL_BUDGET
@given(field=st.sampled_from(["p_ref_w", "q_ref_var", "v_ref_v", "u_max_frac", "base_load_p_w", "step_load_q_var"]),
       frac=st.floats(0, 1))
def test_a_preset_in_the_usual_range_always_simulates(field, frac):
    """Around the paper's values (0.25x to 4x), a preset is never refused: it builds and runs."""
    value = getattr(get_preset("paper"), field) * 0.25 * 16 ** frac
    core = MicrogridCore(1, grid="small6", scenario="random_train", preset={field: min(value, 1.0) if field == "u_max_frac"
                                                                              else value}, max_cycles=5)
    _run_finite(core)


KEYWORDS = {
    "u_max_frac": st.one_of(JSON, st.floats(0, 2)),
    "max_substep_s": st.one_of(JSON, st.floats(0, 1), st.just("auto")),
    "n_envs": st.one_of(JSON, st.integers(-2, 3)),
    "max_cycles": st.one_of(JSON, st.integers(-2, 5)),
}


@BUDGET
@given(key=st.sampled_from(sorted(KEYWORDS)), data=st.data())
def test_a_core_keyword_is_simulated_finitely_or_named(key, data):
    value = data.draw(KEYWORDS[key])
    try:
        core = MicrogridCore(**{"n_envs": 1, "grid": "small6", "scenario": "random_train", key: value})
    except (ValueError, TypeError) as exc:
        assert key in str(exc)
        return
    assert core.n_sub <= 10_000
    _run_finite(core, steps=2)


@SMALL_BUDGET
@given(n_envs=st.integers(1, 3), max_cycles=st.integers(1, 5), u_max_frac=st.floats(1e-3, 1.0),
       max_substep_s=st.one_of(st.just("auto"), st.floats(1e-4, 0.1)), as_numpy=st.booleans())
def test_every_valid_set_of_core_keywords_is_accepted_and_runs(n_envs, max_cycles, u_max_frac, max_substep_s, as_numpy):
    if as_numpy:
        n_envs, max_cycles = np.int64(n_envs), np.int32(max_cycles)
    core = MicrogridCore(n_envs, grid="small6", scenario="random_train", max_cycles=max_cycles,
                         u_max_frac=u_max_frac, max_substep_s=max_substep_s)
    assert core.n_envs == n_envs and core.max_cycles == max_cycles
    np.testing.assert_allclose(core.u_max, u_max_frac * core.v_ref)
    _run_finite(core, steps=2)


# --------------------------------------------------------------------------- Koopman model files
BUNDLE = json.loads(json.dumps(load_bundle("paper", grid="small6").to_dict()))
BUNDLE["models"] = BUNDLE["models"][:1]
BUNDLE["validation"] = {}
BUNDLE_TALLY = Tally()


@BUDGET
@given(path=st.sampled_from(_paths({k: v for k, v in BUNDLE.items()})), value=JSON)
def test_a_mutated_koopman_bundle_loads_or_names_the_field(path, value):
    try:
        bundle = KoopmanBundle.from_dict(_mutated(BUNDLE, path, value), "fuzzed.json")
    except ModelFormatError as exc:
        assert str(exc).startswith("fuzzed.json: ")
        BUNDLE_TALLY.refused += 1
    else:
        BUNDLE_TALLY.accepted += 1
        assert math.isfinite(bundle.control_period_s) and bundle.control_period_s > 0
        for model in bundle.models:
            assert np.isfinite(model.A_).all() and np.isfinite(model.B_).all() and np.isfinite(model.C_).all()


def test_the_koopman_bundle_fuzzing_accepted_some_files():
    if BUNDLE_TALLY.accepted + BUNDLE_TALLY.refused == 0:
        test_a_mutated_koopman_bundle_loads_or_names_the_field()
    BUNDLE_TALLY.require(8)


@SMALL_BUDGET
@given(scale=st.floats(0.5, 2.0), place=st.integers(0, 10**6))
def test_a_valid_koopman_bundle_with_other_numbers_loads_with_those_numbers(scale, place):
    data = copy.deepcopy(BUNDLE)
    model = data["models"][0]
    key = sorted(k for k, v in model.items() if isinstance(v, list) and v and isinstance(v[0], list))[place % 3]
    model[key] = (np.asarray(model[key], dtype=float) * scale).tolist()
    bundle = KoopmanBundle.from_dict(data, "valid.json")
    got = {"A": bundle.models[0].A_, "B": bundle.models[0].B_, "C": bundle.models[0].C_}
    np.testing.assert_allclose(np.asarray(got[key[0]], dtype=float), np.asarray(model[key], dtype=float), rtol=1e-12)


@SMALL_BUDGET
@given(content=st.binary(max_size=200))
def test_any_bytes_as_a_koopman_model_file_are_named(tmp_path_factory, content):
    path = tmp_path_factory.mktemp("models") / "model.json"
    path.write_bytes(content)
    with pytest.raises(ModelFormatError, match=r"Koopman model file .*model\.json|model\.json: "):
        load_bundle(str(path))


# --------------------------------------------------------------------------- accepted means simulated
def _numeric_places(obj):
    return [p for p in _paths(obj) if isinstance(_get(obj, p), (int, float)) and not isinstance(_get(obj, p), bool)]


def _get(obj, path):
    for key in path:
        obj = obj[key]
    return obj


@pytest.mark.parametrize("name", ["load_step", "random_train", "faults/link_loss", "faults/trip",
                                  "faults/random_train", "faults/noise"])
def test_an_accepted_scenario_simulates_with_finite_observations(name):
    base = _shipped_scenario(name)
    base.pop("grid", None)
    base["initial"]["voltage"] = {"kind": "uniform", "low_frac": 0.9, "high_frac": 1.1}
    base.setdefault("events", []).append({"t_s": 0.2, "kind": "load", "buses": [2], "level": {"p_w": 1000.0}})
    places = _numeric_places(base)
    tally = Tally()

    @settings(max_examples=25, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(path=st.sampled_from(places), draw=st.data())
    def check(path, draw):
        data = _mutated(base, path, mutation(draw, _get(base, path), NUMBERS))
        try:
            scenario = scenario_from_dict(data, "fuzzed")
            core = MicrogridCore(2, scenario=scenario, max_cycles=4)
        except ScenarioError:
            tally.refused += 1
            return
        except ValueError as exc:  # accepted by the file format, refused by the simulator's step bound
            assert "too stiff" in str(exc)
            tally.refused += 1
            return
        _run_finite(core, steps=4)
        tally.accepted += 1

    check()
    tally.require(3)


GRID_VALUES = st.one_of(st.sampled_from([0, 1, 2, 3, 6, 7, -1, 1e-6, 1e6, 1e-3, 1e3, 0.5, True, [], [1, 2], [[1, 3]], "L12"]),
                        NUMBERS)


def test_an_accepted_grid_simulates_with_finite_observations():
    base = json.loads((resources.files("mg_envs") / "data" / "grids" / "small6.json").read_text())
    places = _paths(base)

    tally = Tally()

    @settings(max_examples=60, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(changes=st.lists(st.sampled_from(places), min_size=1, max_size=2), draw=st.data())
    def check(changes, draw):
        data = base
        for path in changes:
            try:
                data = _mutated(data, path, mutation(draw, _get(data, path), GRID_VALUES))
            except (KeyError, IndexError, TypeError):  # the first change removed the second's place
                pass
        try:
            grid = grid_from_dict(data, "fuzzed grid")
            core = MicrogridCore(2, grid=grid, scenario="random_train", max_cycles=3)
        except (GridError, ScenarioError, PresetError):
            tally.refused += 1
            return
        except ValueError as exc:
            assert "too stiff" in str(exc)
            tally.refused += 1
            return
        _run_finite(core)
        tally.accepted += 1

    check()
    tally.require(4)
