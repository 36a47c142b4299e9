"""Lifting functions (observables) of the per-inverter Koopman model.

The local state of inverter ``i`` is ``x = [V_i, Vbar]`` (volts): its own voltage and the mean
voltage of its communication neighbours. A lifting maps a batch ``x`` of shape ``(T, 2)`` to
``Psi`` of shape ``(T, n_lift)``. It is built from small terms::

    >>> obs = Observables([OwnVoltage(), NeighbourMean(), Difference(), DifferencePower(2)])
    >>> obs.names
    ['V_i', 'Vbar', 'V_i - Vbar', '(V_i - Vbar)^2']
    >>> obs(np.array([[170.0, 169.0]])).tolist()
    [[170.0, 169.0, 1.0, 1.0]]

Every set begins with ``V_i`` and ``Vbar`` (checked on construction): the MPC reads the
predicted voltages back out of the lifted state through ``C`` (``V_i = C[0] @ psi``,
``Vbar = C[1] @ psi``), and with these two coordinates first that projection exists exactly.

A set is data: ``to_dict()`` gives a JSON-serialisable spec such as
``{"terms": [{"kind": "own_voltage"}, {"kind": "difference_power", "power": 2}, ...]}`` and
``Observables.from_dict`` reads it back.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mg_envs.errors import did_you_mean

__all__ = [
    "Constant",
    "Difference",
    "DifferencePower",
    "NeighbourMean",
    "Observables",
    "OwnVoltage",
    "OwnVoltagePower",
    "Term",
    "get_observables",
    "paper_observables",
    "rich_observables",
]

#: Size of the local state ``x = [V_i, Vbar]``.
N_STATE = 2


class Term(ABC):
    """One group of lifted coordinates. Subclasses set ``kind`` and implement ``_evaluate``."""

    kind: ClassVar[str] = ""
    label: ClassVar[str] = ""  # name of the single coordinate of a plain term

    @property
    def names(self) -> list[str]:
        """Names of the coordinates this term produces, in order."""
        return [self.label]

    @abstractmethod
    def _evaluate(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        """The coordinates for own voltages ``v`` and neighbour means ``vbar`` (both (T,), V)."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Evaluate on ``x`` of shape ``(T, 2)`` (volts); returns ``(T, len(names))``."""
        x = _as_state_batch(x)
        return self._evaluate(x[:, 0], x[:, 1]).reshape(x.shape[0], -1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable spec of this term, e.g. ``{"kind": "difference_power", "power": 2}``."""
        return {"kind": self.kind}


@dataclass(frozen=True)
class OwnVoltage(Term):
    """``V_i``, the inverter's own voltage (V)."""

    kind: ClassVar[str] = "own_voltage"
    label: ClassVar[str] = "V_i"

    def _evaluate(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        return v


@dataclass(frozen=True)
class NeighbourMean(Term):
    """``Vbar``, the mean voltage of the communication neighbours (V)."""

    kind: ClassVar[str] = "neighbour_mean"
    label: ClassVar[str] = "Vbar"

    def _evaluate(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        return vbar


@dataclass(frozen=True)
class Difference(Term):
    """``V_i - Vbar`` (V): the local disagreement that the consensus term penalises."""

    kind: ClassVar[str] = "difference"
    label: ClassVar[str] = "V_i - Vbar"

    def _evaluate(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        return v - vbar


@dataclass(frozen=True)
class Constant(Term):
    """The constant 1: lets the linear model carry the affine offset around V_ref."""

    kind: ClassVar[str] = "constant"
    label: ClassVar[str] = "1"

    def _evaluate(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        return np.ones_like(v)


@dataclass(frozen=True)
class _PowerTerm(Term):
    power: int = 2

    def __post_init__(self) -> None:
        if isinstance(self.power, bool) or not isinstance(self.power, (int, np.integer)) or self.power < 2:
            raise ValueError(
                f"{type(self).__name__}: power must be an integer >= 2 but found {self.power!r} "
                f"(power 1 is the plain term)"
            )

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "power": int(self.power)}


@dataclass(frozen=True)
class DifferencePower(_PowerTerm):
    """``(V_i - Vbar)**power`` (V**power), ``power >= 2``."""

    kind: ClassVar[str] = "difference_power"

    @property
    def names(self) -> list[str]:
        return [f"(V_i - Vbar)^{self.power}"]

    def _evaluate(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        return (v - vbar) ** self.power


@dataclass(frozen=True)
class OwnVoltagePower(_PowerTerm):
    """``V_i**power`` (V**power), ``power >= 2``; the EDMD fit scales columns, so size is harmless."""

    kind: ClassVar[str] = "own_voltage_power"

    @property
    def names(self) -> list[str]:
        return [f"V_i^{self.power}"]

    def _evaluate(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        return v**self.power


_KINDS: dict[str, type[Term]] = {
    cls.kind: cls
    for cls in (OwnVoltage, NeighbourMean, Difference, DifferencePower, Constant, OwnVoltagePower)
}
_PARAMS: dict[str, tuple[str, ...]] = {"difference_power": ("power",), "own_voltage_power": ("power",)}


def _as_state_batch(x: Any) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != N_STATE:
        raise ValueError(
            f"expected x of shape (T, {N_STATE}) with columns (V_i, Vbar) in volts "
            f"but found shape {x.shape}"
        )
    return x


def term_from_dict(spec: Mapping[str, Any]) -> Term:
    """Build one term from its spec, e.g. ``{"kind": "difference_power", "power": 3}``."""
    if not isinstance(spec, Mapping) or "kind" not in spec:
        raise ValueError(f"an observable term must be a mapping with a 'kind' key but found {spec!r}")
    kind = spec["kind"]
    if kind not in _KINDS:
        raise ValueError(
            f"unknown observable kind {kind!r}{did_you_mean(kind, _KINDS)}; "
            f"expected one of {sorted(_KINDS)}"
        )
    allowed = _PARAMS.get(kind, ())
    params = {k: v for k, v in spec.items() if k != "kind"}
    for key in params:
        if key not in allowed:
            raise ValueError(
                f"observable {kind!r}: unknown key {key!r}{did_you_mean(key, allowed)}; "
                f"expected only {['kind', *allowed]}"
            )
    missing = [k for k in allowed if k not in params]
    if missing:
        raise ValueError(f"observable {kind!r}: missing key {missing[0]!r}")
    return _KINDS[kind](**params)


class Observables:
    """An ordered set of lifting terms, concatenated column-wise.

    Args:
        terms: the terms; the first two must be :class:`OwnVoltage` and :class:`NeighbourMean`
            (the MPC reads ``V_i`` and ``Vbar`` back through ``C``). Duplicates are rejected,
            they only make the regression rank deficient.

    Calling the set on ``x`` of shape ``(T, 2)`` returns ``Psi`` of shape ``(T, n_lift)``;
    a single state of shape ``(2,)`` gives ``(n_lift,)``.
    """

    def __init__(self, terms: Sequence[Term]) -> None:
        terms = tuple(terms)
        for t in terms:
            if not isinstance(t, Term):
                raise TypeError(f"expected observable terms (e.g. OwnVoltage()) but found {t!r}")
        if len(terms) < 2 or not isinstance(terms[0], OwnVoltage) or not isinstance(terms[1], NeighbourMean):
            found = [t.kind for t in terms[:2]]
            raise ValueError(
                "an observable set must begin with own_voltage then neighbour_mean (the MPC reads "
                f"V_i and Vbar out of the lifted state through C) but it begins with {found}"
            )
        specs = [t.to_dict() for t in terms]
        for k, spec in enumerate(specs):
            if spec in specs[:k]:
                raise ValueError(f"observable term {spec} appears twice (positions {specs.index(spec)} and {k})")
        self.terms: tuple[Term, ...] = terms
        self._widths = [len(t.names) for t in terms]

    @property
    def names(self) -> list[str]:
        """Names of the lifted coordinates, length ``n_lift``."""
        return [name for t in self.terms for name in t.names]

    @property
    def n_lift(self) -> int:
        """Number of lifted coordinates."""
        return sum(self._widths)

    def __call__(self, x: Any) -> np.ndarray:
        """Lift ``x`` (``(T, 2)`` or ``(2,)``, volts) to ``(T, n_lift)`` or ``(n_lift,)``."""
        arr = np.asarray(x, dtype=float)
        single = arr.ndim == 1
        batch = _as_state_batch(arr[None, :] if single else arr)
        v, vbar = batch[:, 0], batch[:, 1]
        out = np.empty((batch.shape[0], self.n_lift))
        col = 0
        for term, width in zip(self.terms, self._widths):
            out[:, col : col + width] = term._evaluate(v, vbar).reshape(batch.shape[0], width)
            col += width
        return out[0] if single else out

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable spec: ``{"terms": [{"kind": ...}, ...]}``."""
        return {"terms": [t.to_dict() for t in self.terms]}

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any]) -> Observables:
        """Inverse of :meth:`to_dict`; unknown keys or kinds raise ``ValueError`` naming them."""
        if not isinstance(spec, Mapping):
            raise ValueError(f"expected an observables spec mapping {{'terms': [...]}} but found {spec!r}")
        for key in spec:
            if key != "terms":
                raise ValueError(f"observables spec: unknown key {key!r}{did_you_mean(key, ['terms'])}")
        if "terms" not in spec or isinstance(spec["terms"], (str, Mapping)):
            raise ValueError("observables spec: expected key 'terms' holding a list of term specs")
        return cls([term_from_dict(t) for t in spec["terms"]])

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Observables) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return f"Observables({list(self.terms)!r})"


def paper_observables() -> Observables:
    """The paper's basis (§ Koopman algorithm simulations): ``[V_i, Vbar, V_i - Vbar, (V_i - Vbar)^2]``."""
    return Observables([OwnVoltage(), NeighbourMean(), Difference(), DifferencePower(2)])


def rich_observables(cubic: bool = True) -> Observables:
    """The paper's basis plus the constant 1 and, if ``cubic``, ``(V_i - Vbar)^3``."""
    extra: list[Term] = [Constant()] + ([DifferencePower(3)] if cubic else [])
    return Observables([*paper_observables().terms, *extra])


_NAMED = {
    "paper": paper_observables,
    "paper+const": lambda: rich_observables(cubic=False),
    "rich": rich_observables,
}


def get_observables(name: str) -> Observables:
    """Named sets: ``"paper"``, ``"paper+const"`` (paper + 1), ``"rich"`` (paper + 1 + cubic)."""
    if name not in _NAMED:
        raise ValueError(
            f"unknown observable set {name!r}{did_you_mean(name, _NAMED)}; expected one of {list(_NAMED)}"
        )
    return _NAMED[name]()
