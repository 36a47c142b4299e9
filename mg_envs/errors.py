"""Error types of mg_envs.

Every error says what was wrong, where, what was expected and how to fix it. They subclass the
builtin the caller would catch anyway (``ValueError``), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class GridError(ValueError):
    """A grid description (buses, lines, inverters, loads, communication graphs) is invalid."""


class ScenarioError(ValueError):
    """A scenario (file or object) is invalid: the message names the field, the value and the fix."""


class PresetError(ValueError):
    """A parameter preset is unknown or has an invalid value."""


class ActionError(ValueError):
    """An action passed to ``step`` has the wrong shape, is missing an agent or is not finite."""


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """Return ``" (did you mean 'x'?)"`` for the closest of ``choices``, or ``""``."""
    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def reject_unknown_keys(
    given: Iterable[str], allowed: Iterable[str], where: str, error: type[ValueError]
) -> None:
    """Raise ``error`` naming the first key of ``given`` that is not in ``allowed``."""
    allowed = list(allowed)
    for key in given:
        if key not in allowed:
            raise error(
                f"{where}: unknown key {key!r}{did_you_mean(key, allowed)}; "
                f"expected one of {sorted(allowed)}"
            )
