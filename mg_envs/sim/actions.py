"""Actions and reset seeds as the faces receive them, checked before any state changes.

An action is a real number (a Python ``int`` or ``float``, or a numpy integer or float array).
Everything else is refused with :class:`mg_envs.errors.ActionError` naming the agent (and the
row of a vector env) and what was expected: strings such as ``"0.5"`` (numpy would parse them),
booleans (``True`` is not the input 1.0), complex numbers (numpy would drop the imaginary part
with a warning), datetimes and timedeltas (numpy counts ``np.timedelta64`` as an integer),
``None`` and other objects. Non-finite values, numbers beyond the float64 range (``2**2000``, a
``longdouble`` of 1e4000) and wrong shapes are refused by the same helpers, so a step either runs
with valid numbers or changes nothing.
"""

from __future__ import annotations

import math
from numbers import Integral
from typing import Any, Sequence

import numpy as np

from mg_envs.errors import ActionError

#: numpy dtype kinds accepted as actions: signed and unsigned integers, floats.
REAL_KINDS = "iuf"
#: the dtypes of the common case, checked by identity (builtin dtypes are singletons)
F32 = np.dtype(np.float32)
F64 = np.dtype(np.float64)
EXPECTED = "expected a finite number in [-1, 1]"


def show_value(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _kind_name(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of dtype {value.dtype}"
    return f"a {type(value).__name__}"


def agent_action(value: Any, agent: str) -> float:
    """The action of one PettingZoo ``agent`` (shape ``(1,)`` or ``()``) as a float.

    Raises :class:`ActionError` for a value that is not a real number, a wrong shape or a
    non-finite number. The common case (a float32/float64 array of shape (1,)) is one check.
    """
    if type(value) is np.ndarray and value.shape == (1,) and (value.dtype is F32 or value.dtype is F64):
        x = float(value[0])
    else:
        x = _scalar(value, agent)
    if not math.isfinite(x):
        raise ActionError(f"action for agent {agent!r} is {np.float64(x)!r}; {EXPECTED}")
    return x


def agent_action_pair(value: Any, agent: str) -> np.ndarray:
    """The action (a_V, a_omega) of one agent of the voltage-and-frequency task as float64 (2,).

    Raises :class:`ActionError` naming the agent for anything but two real numbers (shape (2,)):
    strings, booleans, objects, a wrong shape; non-finite entries are refused by the core.
    """
    if type(value) is np.ndarray and value.shape == (2,) and (value.dtype is F32 or value.dtype is F64):
        return value.astype(np.float64)
    if isinstance(value, NOT_REAL) or is_real_scalar(value):
        raise ActionError(f"action for agent {agent!r} is {show_value(value)} ({_kind_name(value)}); expected two "
                          "finite numbers (a_V, a_omega) in [-1, 1], shape (2,)")
    arr = value if isinstance(value, np.ndarray) else _as_array(value, agent)
    if arr.shape != (2,):
        raise ActionError(f"action for agent {agent!r} has shape {arr.shape}; expected shape (2,) (a_V, a_omega)")
    out = np.empty(2)
    for k in range(2):
        x = arr[k]
        if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in REAL_KINDS:
            x = x[()]
        if not is_real_scalar(x):
            raise ActionError(f"action for agent {agent!r}, component {('a_V', 'a_omega')[k]}, is {show_value(x)} "
                              f"({_kind_name(x)}); {EXPECTED}")
        out[k] = as_float(x, f"agent {agent!r}")
    return out


#: numpy scalars that count as integers (``np.timedelta64`` subclasses ``np.signedinteger``) or
#: as numbers but are not real numbers
NOT_REAL = (bool, np.bool_, np.timedelta64, np.datetime64)


def is_real_scalar(x: Any) -> bool:
    """Whether ``x`` is one real number an action may be: a Python or numpy int or float."""
    return isinstance(x, (float, Integral, np.floating)) and not isinstance(x, NOT_REAL)


def as_float(x: Any, where: str) -> float:
    """The real scalar ``x`` (:func:`is_real_scalar`) as a float, or ActionError naming ``where``
    (``agent 'inverter_2'``) and the value when it lies beyond the float64 range."""
    try:
        y = float(x)
    except OverflowError:
        y = math.inf
    if math.isinf(y) and not (isinstance(x, (float, np.floating)) and np.isinf(x)):
        raise ActionError(f"action for {where} is {show_value(x)}, beyond the float64 range; {EXPECTED}")
    return y


def _scalar(value: Any, agent: str) -> float:
    if isinstance(value, NOT_REAL):
        raise ActionError(f"action for agent {agent!r} is {show_value(value)} ({_kind_name(value)}); {EXPECTED}")
    if is_real_scalar(value):
        return as_float(value, f"agent {agent!r}")
    arr = value if isinstance(value, np.ndarray) else _as_array(value, agent)
    if arr.dtype.kind == "O" and arr.size == 1 and is_real_scalar(arr.reshape(1)[0]):
        arr = np.array(as_float(arr.reshape(1)[0], f"agent {agent!r}")).reshape(arr.shape)  # [2**70]
    if arr.dtype.kind not in REAL_KINDS:
        kind = _kind_name(arr if isinstance(value, (np.ndarray, list, tuple)) else value)
        raise ActionError(f"action for agent {agent!r} is {show_value(value)} ({kind}); {EXPECTED}")
    if arr.shape not in ((1,), ()):
        raise ActionError(f"action for agent {agent!r} has shape {arr.shape}; expected shape (1,)")
    return as_float(arr.reshape(1)[0], f"agent {agent!r}")


def _as_array(value: Any, agent: str) -> np.ndarray:
    """``value`` as an array without conversion (so that strings stay strings), or ActionError."""
    if isinstance(value, (str, bytes, complex)) or value is None:
        raise ActionError(f"action for agent {agent!r} is {show_value(value)} ({_kind_name(value)}); {EXPECTED}")
    try:
        return np.asarray(value)
    except (TypeError, ValueError):
        raise ActionError(f"action for agent {agent!r} is {show_value(value)} ({_kind_name(value)}); {EXPECTED}") from None


def joint_actions(actions: Any, agents: Sequence[str], shape: tuple[int, ...], check_finite: bool = True) -> np.ndarray:
    """A Gymnasium (``shape = (n_inv,)``) or vector-env (``(n_envs, n_inv)``) action as float64.

    Refuses, naming the agent (and the row), entries that are not real numbers and (with
    ``check_finite``; the core checks again before stepping) non-finite entries; a wrong shape
    names the expected one.
    """
    if type(actions) is np.ndarray and actions.dtype.kind in REAL_KINDS:
        arr = actions
    else:
        arr = _joint_array(actions, agents, shape)
    if arr.shape != shape:
        what = "(num_envs, n_inverters)" if len(shape) == 2 else "(one per inverter)"
        raise ActionError(f"expected {'actions' if len(shape) == 2 else 'an action'} of shape {shape} {what} "
                          f"but found {arr.shape}")
    if arr.dtype.kind == "f" and arr.dtype.itemsize > 8:  # longdouble: beyond float64 is not inf
        wide = np.isfinite(arr) & (np.abs(arr) > np.finfo(np.float64).max)
        if wide.any():
            index = np.argwhere(wide)[0]
            as_float(arr[tuple(index)], _where(index, agents, len(shape)))
    arr = np.asarray(arr, dtype=np.float64)
    if not check_finite:
        return arr
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ActionError(f"action for {_where(np.argwhere(bad)[0], agents, len(shape))} is "
                          f"{np.float64(arr[tuple(np.argwhere(bad)[0])])!r}; {EXPECTED}")
    return arr


def _where(index, agents: Sequence[str], ndim: int) -> str:
    index = [int(k) for k in index]
    agent = agents[index[-1]] if index and index[-1] < len(agents) else "?"
    return f"row {index[0]}, agent {agent!r}" if ndim == 2 else f"agent {agent!r}"


def _joint_array(actions: Any, agents: Sequence[str], shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(actions, (str, bytes, bool, np.bool_, complex)) or actions is None:
        raise ActionError(f"actions={show_value(actions)} ({_kind_name(actions)}): expected a real array of shape {shape}")
    try:
        arr = np.asarray(actions)
    except (TypeError, ValueError):
        raise ActionError(f"actions={show_value(actions)}: expected a real array of shape {shape}") from None
    if arr.dtype.kind in REAL_KINDS and not isinstance(actions, (list, tuple)):
        return arr
    if arr.shape == shape and isinstance(actions, (list, tuple)):  # numpy makes [0.0, True] floats
        arr = np.asarray(actions, dtype=object) if arr.dtype.kind in REAL_KINDS else arr
    elif arr.dtype.kind in REAL_KINDS:
        return arr
    if arr.shape != shape:
        raise ActionError(f"actions={show_value(actions)}: expected a real array of shape {shape} but found shape "
                          f"{arr.shape} ({_kind_name(arr if isinstance(actions, (np.ndarray, list, tuple)) else actions)})")
    out = np.empty(arr.shape, dtype=np.float64)
    for index in np.ndindex(arr.shape):
        x = arr[index]
        if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in REAL_KINDS:
            x = x[()]
        if not is_real_scalar(x):
            raise ActionError(f"action for {_where(index, agents, len(shape))} is {show_value(x)} "
                              f"({_kind_name(x)}); {EXPECTED}")
        out[index] = as_float(x, _where(index, agents, len(shape)))
    return out


def check_seed(seed: Any, where: str = "reset(seed=...)") -> int | None:
    """``seed`` as None or a Python int >= 0, else ValueError naming it.

    The one seed rule of every face: None, an ``int`` or a numpy integer scalar (``np.int64(5)``)
    or 0-d integer array (``np.array(5)``), >= 0. Booleans, floats (even ``5.0``), strings, numpy
    datetimes and timedeltas (numpy counts them as integers) and sequences are refused; a vector
    env takes a sequence of such seeds, one per row (:class:`mg_envs.envs.vector_env.MicrogridVectorEnv`).
    """
    if seed is None:
        return None
    if isinstance(seed, np.ndarray) and seed.ndim == 0 and seed.dtype.kind in "iu":
        seed = seed[()]
    if (isinstance(seed, (bool, np.bool_, np.timedelta64, np.datetime64)) or not isinstance(seed, Integral)
            or seed < 0):
        raise ValueError(f"{where}: seed={show_value(seed)}; expected None or an integer >= 0 (a Python int, "
                         "a numpy integer or a 0-d integer array)")
    return int(seed)


def check_entropy(seed: Any, where: str = "reset(seed=...)") -> int | tuple[int, ...] | None:
    """``seed`` as None, an int >= 0 (:func:`check_seed`) or a non-empty sequence of ints >= 0 (the
    entropy of a :class:`numpy.random.SeedSequence`, as the data collectors seed their rows), else
    ValueError. ``None`` inside a sequence is refused: it is not entropy."""
    if isinstance(seed, (list, tuple)) or (isinstance(seed, np.ndarray) and seed.ndim == 1):
        if len(seed) == 0:
            raise ValueError(f"{where}: seed=[]; expected None, an integer >= 0 or a non-empty list of them")
        out = []
        for k, s in enumerate(seed):
            if s is None:
                raise ValueError(f"{where} [{k}]: seed=None inside a sequence; expected an integer >= 0")
            out.append(check_seed(s, f"{where} [{k}]"))
        return tuple(out)
    return check_seed(seed, where)
