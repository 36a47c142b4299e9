"""Fault scenarios as data: the ``faults`` block of a scenario file, fault events, random faults.

Two kinds of fault live in a scenario:

* a ``faults`` block with the imperfections that hold for the whole episode::

      "faults": {"packet_drop_prob": 0.3, "comm_delay_steps": 2, "measurement_delay_steps": 1,
                 "noise_std": {"v": 0.5, "p": 50.0, "q": 50.0, "omega": 0.01}}

  (probability per link and control step; delays in control steps; standard deviations in V,
  W, var and rad/s), and optionally ``"random": {...}`` (:class:`RandomFaults`) to draw faults
  afresh at every reset;
* timed fault events: ``{"t_s": 3.0, "kind": "link", "edges": [[1, 2]], "status": "down"}``
  (and ``"up"``) for a lost or restored link, ``{"t_s": 4.0, "kind": "trip", "inverters": [2]}``
  and ``{"t_s": 7.0, "kind": "reconnect", "inverters": [2]}`` for an inverter that leaves the
  network and comes back.

Inverters are 1-based here as in the scenario files. A fault event changes the network
configuration as :func:`mg_envs.scenarios.schedule.apply_event` says; random faults are drawn by
:func:`mg_envs.scenarios.sampling.sample_faults`; the run-time models (the faulty channel and
the noisy measurements) are in :mod:`mg_envs.sim.fault_channel`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mg_envs import validate as check
from mg_envs.errors import ScenarioError, did_you_mean, reject_unknown_keys

E = ScenarioError
#: Event kinds that are faults (the others are in :data:`mg_envs.scenarios.scenario.EVENT_KINDS`).
FAULT_EVENT_KINDS = ("link", "trip", "reconnect")
#: The measured signals, in the order of :attr:`NoiseSpec.stds`.
SIGNALS = ("v", "p", "q", "omega")
#: Kinds a :class:`RandomFaults` draws from.
RANDOM_KINDS = ("link_loss", "packet_drop", "delay", "noise", "trip")
MAX_DELAY_STEPS = 1000


@dataclass(frozen=True)
class NoiseSpec:
    """Standard deviations of the Gaussian measurement noise: V (V), P (W), Q (var), omega (rad/s)."""

    v: float = 0.0
    p: float = 0.0
    q: float = 0.0
    omega: float = 0.0

    @property
    def stds(self) -> np.ndarray:
        return np.array([self.v, self.p, self.q, self.omega])


@dataclass(frozen=True)
class RandomFaults:
    """Faults drawn at every reset: ``n_faults`` of ``kinds`` (weights), at times in ``time_s``.

    A link loss or a trip lasts a time drawn in ``outage_s`` (then the link is restored or the
    inverter reconnects, if still inside the episode); a packet drop draws its probability in
    ``drop_prob``, a delay its steps in ``delay_steps``, noise a multiple of ``noise_std`` in
    ``noise_scale``.
    """

    kinds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(RANDOM_KINDS, 1.0), hash=False)
    n_faults: tuple[int, int] = (1, 2)
    time_s: tuple[float, float] = (1.0, 6.0)
    outage_s: tuple[float, float] = (1.0, 3.0)
    drop_prob: tuple[float, float] = (0.1, 0.5)
    delay_steps: tuple[int, int] = (1, 3)
    noise_std: NoiseSpec = NoiseSpec(0.5, 50.0, 50.0, 0.01)
    noise_scale: tuple[float, float] = (0.5, 2.0)


@dataclass(frozen=True)
class FaultSpec:
    """The ``faults`` block of a scenario (see the module docstring)."""

    packet_drop_prob: float = 0.0
    comm_delay_steps: int = 0
    measurement_delay_steps: int = 0
    noise: NoiseSpec = NoiseSpec()
    random: RandomFaults | None = None


def _noise(data, where: str) -> NoiseSpec:
    data = check.mapping(data, where, E, '{"v": 0.5, "p": 50.0, "q": 50.0, "omega": 0.01}')
    reject_unknown_keys(data, set(SIGNALS), where, ScenarioError)
    units = {"v": "V", "p": "W", "q": "var", "omega": "rad/s"}
    return NoiseSpec(**{k: check.number(data.get(k, 0.0), f"{where}.{k}", E, minimum=0.0,
                                        maximum=check.MAX_POWER_W, unit=units[k]) for k in SIGNALS})


def _random(data, where: str, duration_s: float) -> RandomFaults:
    keys = {"kinds", "n_faults", "time_s", "outage_s", "drop_prob", "delay_steps", "noise_std", "noise_scale"}
    data = check.mapping(data, where, E, '{"kinds": {"link_loss": 1, "trip": 1}, "n_faults": [1, 2]}')
    reject_unknown_keys(data, keys, where, ScenarioError)
    kinds = dict(check.mapping(data.get("kinds", dict.fromkeys(RANDOM_KINDS, 1.0)), f"{where}.kinds", E,
                               '{"link_loss": 1, "packet_drop": 1}'))
    for k, w in kinds.items():
        if k not in RANDOM_KINDS:
            raise ScenarioError(f"{where}.kinds: unknown kind {k!r}{did_you_mean(k, RANDOM_KINDS)}; "
                                f"expected some of {RANDOM_KINDS}")
        kinds[k] = check.number(w, f"{where}.kinds.{k}", E, minimum=0.0, maximum=1e12)
    if sum(kinds.values()) <= 0:
        raise ScenarioError(f"{where}.kinds={kinds}; expected at least one positive weight")
    d = RandomFaults()
    drop = check.pair(data.get("drop_prob", list(d.drop_prob)), f"{where}.drop_prob", E, minimum=0.0, maximum=1.0)
    return RandomFaults(
        kinds=kinds,
        n_faults=check.pair(data.get("n_faults", list(d.n_faults)), f"{where}.n_faults", E, whole=True,
                            maximum=check.MAX_EVENTS),
        time_s=check.pair(data.get("time_s", list(d.time_s)), f"{where}.time_s", E, minimum=0.0, maximum=duration_s),
        outage_s=check.pair(data.get("outage_s", list(d.outage_s)), f"{where}.outage_s", E, minimum=0.0,
                            maximum=duration_s),
        drop_prob=drop,
        delay_steps=check.pair(data.get("delay_steps", list(d.delay_steps)), f"{where}.delay_steps", E, whole=True,
                               maximum=MAX_DELAY_STEPS),
        noise_std=_noise(data["noise_std"], f"{where}.noise_std") if "noise_std" in data else d.noise_std,
        noise_scale=check.pair(data.get("noise_scale", list(d.noise_scale)), f"{where}.noise_scale", E,
                               minimum=0.0, maximum=check.MAX_SCALE),
    )


def faults_from_dict(data, where: str = "faults", duration_s: float = float("inf")) -> FaultSpec:
    """The :class:`FaultSpec` of a scenario's ``faults`` block, every field checked with a named error."""
    data = check.mapping(data, where, E, '{"packet_drop_prob": 0.3, "comm_delay_steps": 2}')
    reject_unknown_keys(data, {"packet_drop_prob", "comm_delay_steps", "measurement_delay_steps", "noise_std",
                               "random"}, where, ScenarioError)
    return FaultSpec(
        packet_drop_prob=check.probability(data.get("packet_drop_prob", 0.0), f"{where}.packet_drop_prob", E),
        comm_delay_steps=check.integer(data.get("comm_delay_steps", 0), f"{where}.comm_delay_steps", E,
                                       maximum=MAX_DELAY_STEPS),
        measurement_delay_steps=check.integer(data.get("measurement_delay_steps", 0),
                                              f"{where}.measurement_delay_steps", E, maximum=MAX_DELAY_STEPS),
        noise=_noise(data.get("noise_std", {}), f"{where}.noise_std"),
        random=None if data.get("random") is None else _random(data["random"], f"{where}.random", duration_s),
    )


def fault_event_fields(data: dict, kind: str, where: str) -> dict:
    """The :class:`mg_envs.scenarios.scenario.Event` keywords of a fault event (``t_s`` and ``kind`` aside)."""
    if kind == "link":
        reject_unknown_keys(data, {"t_s", "kind", "edges", "status"}, where, ScenarioError)
        raw = check.sequence(data.get("edges"), f"{where}.edges", E, "[[1, 2]] (inverter pairs)", non_empty=True)
        edges = tuple(check.edge(e, f"{where}.edges[{k}]", E) for k, e in enumerate(raw))
        status = check.string(data.get("status"), f"{where}.status", E, choices=("down", "up"))
        return {"edges": edges, "closed": status == "up"}
    reject_unknown_keys(data, {"t_s", "kind", "inverters"}, where, ScenarioError)
    raw = check.sequence(data.get("inverters"), f"{where}.inverters", E, "[2] (inverter numbers)", non_empty=True)
    return {"inverters": tuple(check.integer(x, f"{where}.inverters[{k}]", E) for k, x in enumerate(raw))}


def check_fault_events(events, n_inv: int, where: str) -> None:
    """Check fault events' inverters against the grid: numbers in 1..n_inv, a trip of a connected
    inverter and a reconnection of a tripped one, never every inverter tripped at once."""
    on = np.ones(n_inv, dtype=bool)
    for k, ev in sorted(enumerate(events), key=lambda ke: ke[1].t_s):
        loc = f"{where}: events[{k}]"
        if ev.kind == "link":
            for a, b in ev.edges:
                if not (1 <= a <= n_inv and 1 <= b <= n_inv) or a == b:
                    raise ScenarioError(f"{loc}.edges has ({a}, {b}); expected two different inverters in 1..{n_inv}")
        elif ev.kind in ("trip", "reconnect"):
            for i in ev.inverters:
                if not 1 <= i <= n_inv:
                    raise ScenarioError(f"{loc}.inverters names inverter {i}; the grid's inverters are 1..{n_inv}")
                if on[i - 1] != (ev.kind == "trip"):
                    state = "connected" if on[i - 1] else "tripped"
                    raise ScenarioError(f"{loc}: inverter {i} is already {state} at t_s={ev.t_s}; a {ev.kind} "
                                        f"needs a {'connected' if ev.kind == 'trip' else 'tripped'} inverter")
                on[i - 1] = ev.kind == "reconnect"
            if not on.any():
                raise ScenarioError(f"{loc} trips the last connected inverter at t_s={ev.t_s}; at least one "
                                    "inverter must stay connected")


def has_faults(scenario) -> bool:
    """True when a scenario has a ``faults`` block or fault events (the fault machinery is used)."""
    return scenario.faults is not None or any(ev.kind in FAULT_EVENT_KINDS for ev in scenario.events)


def may_trip(scenario) -> bool:
    """True when an episode of ``scenario`` can trip an inverter (fixed events or random faults)."""
    rnd = None if scenario.faults is None else scenario.faults.random
    return any(ev.kind == "trip" for ev in scenario.events) or (rnd is not None and rnd.kinds.get("trip", 0) > 0)


def max_reconnections(scenario, n_inv: int) -> np.ndarray:
    """(n_inv,) the most reconnections an inverter can have in one episode of ``scenario``."""
    out = np.zeros(n_inv, dtype=np.int64)
    for ev in scenario.events:
        if ev.kind == "reconnect":
            for i in ev.inverters:
                out[i - 1] += 1
    rnd = None if scenario.faults is None else scenario.faults.random
    if rnd is not None and rnd.kinds.get("trip", 0) > 0:
        out += 1  # a random draw trips an inverter at most once per episode
    return out
