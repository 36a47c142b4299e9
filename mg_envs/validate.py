"""Checks of user input, one per kind of value, shared by every reader of files and keywords.

Each helper takes the value, ``where`` (the field's path as the user wrote it, e.g.
``"scenario file x.json: events[2].t_s"``) and the error type to raise (``ScenarioError``,
``GridError``, ``PresetError``, ...), and either returns the value in its canonical Python type
or raises that error naming the field, the value and what was expected. Nothing here converts
silently: ``True`` is not the number 1, ``"B4"`` is not a list of lines, ``2.5`` is not a count.

The physical bounds below are wide (they reject only values no microgrid has) and exist so that
every accepted value keeps the simulation's arithmetic finite; the RK4 substep cap keeps every
control step bounded in time (:func:`checked_substeps`).
"""

from __future__ import annotations

import json
import math
import operator
from collections.abc import Mapping
from numbers import Integral, Real
from pathlib import Path
from typing import Any

from mg_envs.errors import did_you_mean

#: Largest power of one load, set point or load level (W or var): a terawatt.
MAX_POWER_W = 1e12
#: Largest count in a file (events, windows, edges): beyond it a draw would not fit in memory.
MAX_COUNT = 2**31 - 1
#: Most RK4 substeps per control step. The shipped grids use 1-50; a configuration that needs
#: more is so stiff (tiny filter constant, huge droop gains or loads, tiny line inductances) that
#: one step would run for minutes inside compiled code, where it cannot be interrupted.
MAX_SUBSTEPS = 10_000
#: Most control steps per episode a scenario may describe (about 3 years at 0.1 s).
MAX_STEPS = 10**9
#: Largest load scale (x the preset's base load) a scenario may ask for.
MAX_SCALE = 1e6
#: Largest initial voltage as a fraction of V_ref.
MAX_VOLTAGE_FRAC = 10.0
#: Most events a random scenario may draw per episode.
MAX_EVENTS = 10_000
#: Most identification windows (each one a simulation of the whole grid).
MAX_WINDOWS = 10_000


def show(value: Any) -> str:
    """``repr(value)``, cut to 80 characters (a value in an error message)."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


_show = show


def number(value: Any, where: str, error: type[Exception] = ValueError, *, minimum: float | None = None,
           maximum: float | None = None, positive: bool = False, unit: str = "") -> float:
    """``value`` as a finite float in [minimum, maximum] (``positive``: > minimum or > 0).

    Booleans, strings, None and containers are refused, as are integers too large for a float.
    """
    if isinstance(value, bool) or type(value).__name__ == "bool_" or not isinstance(value, Real):
        raise error(f"{where}={_show(value)}; expected a finite number{_range(minimum, maximum, positive, unit)}")
    try:
        x = float(value)
    except OverflowError:
        raise error(f"{where}={_show(value)}; expected a finite number{_range(minimum, maximum, positive, unit)}") from None
    if not math.isfinite(x):
        raise error(f"{where}={x!r}; expected a finite number{_range(minimum, maximum, positive, unit)}")
    low = 0.0 if positive and minimum is None else minimum
    if (low is not None and (x < low or (positive and x <= low))) or (maximum is not None and x > maximum):
        raise error(f"{where}={x!r}; expected a number{_range(minimum, maximum, positive, unit)}")
    return x


def _range(minimum, maximum, positive, unit) -> str:
    u = f" {unit}" if unit else ""
    if positive and minimum is None:
        minimum = 0.0
    if minimum is not None and maximum is not None:
        return f" in {'(' if positive else '['}{minimum:g}, {maximum:g}]{u}"
    if minimum is not None:
        return f" {'>' if positive else '>='} {minimum:g}{u}"
    if maximum is not None:
        return f" <= {maximum:g}{u}"
    return f" ({unit})" if unit else ""


def integer(value: Any, where: str, error: type[Exception] = ValueError, *, minimum: int = 0,
            maximum: int = MAX_COUNT) -> int:
    """``value`` as an int in [minimum, maximum]; a float is accepted only when it is whole (2.0)."""
    whole = isinstance(value, Integral) or (isinstance(value, float) and math.isfinite(value) and value == int(value))
    if isinstance(value, bool) or not whole or not minimum <= value <= maximum:
        raise error(f"{where}={_show(value)}; expected an integer in [{minimum}, {maximum}]")
    return int(value)


def probability(value: Any, where: str, error: type[Exception] = ValueError) -> float:
    """``value`` as a probability in [0, 1]."""
    x = number(value, where, error)
    if not 0.0 <= x <= 1.0:
        raise error(f"{where}={x!r}; expected a probability in [0, 1]")
    return x


def string(value: Any, where: str, error: type[Exception] = ValueError, *, choices=None) -> str:
    """``value`` as a str (one of ``choices`` when given, with "did you mean")."""
    if not isinstance(value, str):
        hint = f"one of {tuple(choices)}" if choices is not None else "a string"
        raise error(f"{where}={_show(value)}; expected {hint}")
    if choices is not None and value not in choices:
        raise error(f"{where}={value!r}{did_you_mean(value, choices)}; expected one of {tuple(choices)}")
    return value


def mapping(value: Any, where: str, error: type[Exception] = ValueError, example: str = "") -> dict:
    """``value`` as a dict with string keys (a JSON object)."""
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        like = f" like {example}" if example else ""
        raise error(f"{where}={_show(value)}; expected an object{like}")
    return dict(value)


def sequence(value: Any, where: str, error: type[Exception] = ValueError, example: str = "",
             non_empty: bool = False) -> list:
    """``value`` as a list (a JSON array; a tuple is accepted, a string or dict is not)."""
    if not isinstance(value, (list, tuple)) or (non_empty and not value):
        like = f" like {example}" if example else ""
        kind = "a non-empty list" if non_empty else "a list"
        raise error(f"{where}={_show(value)}; expected {kind}{like}")
    return list(value)


def strings(value: Any, where: str, error: type[Exception] = ValueError, example: str = "",
            non_empty: bool = False) -> tuple[str, ...]:
    """``value`` as a tuple of strings (a JSON array of strings)."""
    items = sequence(value, where, error, example, non_empty)
    return tuple(string(x, f"{where}[{k}]", error) for k, x in enumerate(items))


def pair(value: Any, where: str, error: type[Exception] = ValueError, *, whole: bool = False,
         minimum: float | None = None, maximum: float | None = None) -> tuple:
    """``value`` as a ``(low, high)`` pair with low <= high (integers with ``whole``)."""
    if not (isinstance(value, (list, tuple)) and len(value) == 2):
        raise error(f"{where}={_show(value)}; expected a [low, high] pair")
    if whole:
        lo, hi = (integer(x, f"{where}[{k}]", error, minimum=int(minimum or 0),
                          maximum=MAX_COUNT if maximum is None else int(maximum)) for k, x in enumerate(value))
    else:
        lo, hi = (number(x, f"{where}[{k}]", error, minimum=minimum, maximum=maximum) for k, x in enumerate(value))
    if lo > hi:
        raise error(f"{where}={_show(list(value))}; expected low <= high")
    return lo, hi


def edge(value: Any, where: str, error: type[Exception] = ValueError) -> tuple[int, int]:
    """``value`` as an undirected edge ``(low, high)`` of two integers, written in either order
    (``[2, 1]`` is ``(1, 2)``, as in a grid's communication graphs); the ends are checked against
    the inverters by the caller, which knows them."""
    if not (isinstance(value, (list, tuple)) and len(value) == 2):
        raise error(f"{where}={_show(value)}; expected an [inverter, inverter] pair")
    a, b = (integer(x, f"{where}[{k}]", error) for k, x in enumerate(value))
    return (a, b) if a <= b else (b, a)


def numbers(value: Any, where: str, error: type[Exception] = ValueError, **bounds) -> "float | tuple[float, ...]":
    """A number, or a non-empty list of numbers (returned as a tuple), each checked by :func:`number`."""
    if isinstance(value, (list, tuple)) or type(value).__name__ == "ndarray":
        items = list(value)
        if not items:
            raise error(f"{where}=[]; expected a number or a non-empty list of numbers")
        return tuple(number(x, f"{where}[{k}]", error, **bounds) for k, x in enumerate(items))
    return number(value, where, error, **bounds)


def matrix(value: Any, where: str, error: type[Exception] = ValueError) -> "np.ndarray":
    """``value`` (nested lists of numbers, as JSON holds a matrix) as a finite 2-D float array.

    Booleans, strings and ragged rows are refused (numpy would turn ``true`` into 1.0).
    """
    import numpy as np

    rows = sequence(value, where, error, "[[1.0, 0.0], [0.0, 1.0]]", non_empty=True)
    width = None
    for i, row in enumerate(rows):
        row = sequence(row, f"{where}[{i}]", error, "[1.0, 0.0] (one row of the matrix)", non_empty=True)
        if width is not None and len(row) != width:
            raise error(f"{where}[{i}] has {len(row)} entries; expected {width} like the rows before it")
        width = len(row)
        for j, x in enumerate(row):
            if isinstance(x, float) and not math.isfinite(x):
                raise error(f"{where} contains non-finite values (first at [{i}][{j}]: {x!r}); expected finite numbers")
            number(x, f"{where}[{i}][{j}]", error)
    return np.array(rows, dtype=float)


def read_json(path: "str | Path", what: str, error: type[Exception] = ValueError) -> Any:
    """The JSON content of the file ``path`` (``what``: "scenario file", "grid file", ...).

    A missing file, a folder, binary content, invalid or too deeply nested JSON are ``error``s
    that name the file.
    """
    path = Path(path)
    if not path.exists():
        raise error(f"{what} {path} does not exist")
    if not path.is_file():
        raise error(f"{what} {path} is not a file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{what} {path} is not a text file (byte {exc.start} is not UTF-8); expected JSON") from None
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{what} {path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise error(f"{what} {path} is nested too deeply to be a {what}") from None


def check_core_keywords(n_envs: Any, u_max_frac: Any, max_substep_s: Any, **words: Any) -> None:
    """Raise ``ValueError`` naming the keyword unless ``n_envs`` is an integer >= 1, ``u_max_frac``
    None or a number in (0, 1], ``max_substep_s`` ``"auto"`` or a positive number of seconds and
    every keyword of ``words`` (``physics``, ``backend``, ...) a string (the caller checks which)."""
    for key, value in words.items():
        if not isinstance(value, str):
            raise ValueError(f"{key}={_show(value)}; expected a string naming one of the choices")
    try:
        count = None if isinstance(n_envs, bool) else operator.index(n_envs)
    except TypeError:
        count = None
    if count is None or count < 1:
        raise ValueError(f"n_envs={_show(n_envs)}: expected an integer >= 1")
    if u_max_frac is not None:
        number(u_max_frac, "u_max_frac", ValueError, maximum=1.0, positive=True, unit="x V_ref")
    if not (isinstance(max_substep_s, str) and max_substep_s == "auto"):
        try:
            number(max_substep_s, "max_substep_s", ValueError, positive=True)
        except ValueError:
            raise ValueError(f"max_substep_s={_show(max_substep_s)}: expected 'auto' or a positive number "
                             "of seconds") from None


def substep_count(dt_s: float, max_substep_s: float, fastest_eigenvalue: float | None = None) -> int:
    """RK4 substeps per control step of ``dt_s`` for a substep of at most ``max_substep_s``
    (:func:`checked_substeps`; ``fastest_eigenvalue`` (1/s) when the substep was chosen from it)."""
    ratio = dt_s / max_substep_s if max_substep_s > 0 else math.inf
    if fastest_eigenvalue is None and not ratio <= MAX_SUBSTEPS:
        raise ValueError(
            f"max_substep_s={max_substep_s!r}: {ratio:.3g} RK4 substeps per control step of {dt_s:g} s; "
            f"expected at most {MAX_SUBSTEPS} (max_substep_s >= {dt_s / MAX_SUBSTEPS:.3g} s)"
        )
    return checked_substeps(math.ceil(ratio - 1e-9) if math.isfinite(ratio) else math.inf, dt_s, fastest_eigenvalue)


def checked_substeps(n_sub: float, dt_s: float, fastest_eigenvalue: float | None = None) -> int:
    """``n_sub`` RK4 substeps per control step of ``dt_s`` as an int, or ``ValueError`` when it
    exceeds :data:`MAX_SUBSTEPS` (a step would run unbounded inside compiled code)."""
    if math.isfinite(n_sub) and n_sub <= MAX_SUBSTEPS:
        return max(1, int(n_sub))
    if fastest_eigenvalue is None:
        raise ValueError(f"{n_sub:.3g} RK4 substeps per control step of {dt_s:g} s; expected at most {MAX_SUBSTEPS}")
    raise ValueError(
        f"the grid and preset are too stiff to simulate: their fastest mode is {fastest_eigenvalue:.3g} 1/s, "
        f"which needs {n_sub:.3g} RK4 substeps per control step of {dt_s:g} s (at most {MAX_SUBSTEPS}); "
        "check the preset's tau_s (filter time constant), droop gains m_rad_s_per_w and n_v_per_var, "
        "the loads, and the lines' l_mh and r_ohm"
    )
