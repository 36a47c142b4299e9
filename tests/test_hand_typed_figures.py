"""No measured figure is typed by hand in README.md or docs/: every one sits in a generated block.

A generated block (``<!-- generated:KEY -->`` ... ``<!-- /generated -->``) is written from a
results file by ``benchmarks/update_docs.py``; ``tests/test_generated_docs.py`` checks that each
block is what its results file gives. This test checks the rest of the text. docs/results.md is
not scanned: ``mg-eval reproduce`` writes it whole.

**What counts as a measured figure.** A number (with decimals, thousands separators or a range
such as ``3.7–4.5``) followed by a unit that only a measurement produces:

* a compute time: ``ns``, ``µs``/``us``, ``ms``; seconds or minutes when the text makes them a
  cost (``takes 20 s``, ``about 2-3 min``, ``0.2 s per cycle``, ``(~25 s)``);
* a rate: ``agent-steps/s``, ``env-steps/s``, ``steps/s``, ``... per second``;
* a magnitude with a ``k`` or ``M`` suffix (``13.8 k``, ``1.26 M``);
* a ratio: a number before ``x`` or ``×`` that multiplies nothing (``3.81x``, ``4.12×``), or
  ``N times faster / slower / smaller / larger / ...``;
* a memory size: ``B``, ``kB``, ``MB``, ``GB``, ``bytes``;
* a percentage;
* a number in a table column whose header carries such a unit (``solver (µs)``, ``RMS dev (%)``,
  ``agent-steps/s``) or an episode cost (``(V²)``).

**What is allowed** (each candidate needs one reason, named in a failure):

* ``setting``: the number is assigned, bounded or a factor, not measured: ``T_s = 0.1 s``,
  ``≤ 1.2``, ``±0.5 %``, ``< 1e-6``, ``23 × 4.35 ms``, ``min(5 ms, ...)``, ``at most 5 ms``,
  ``the 20 % target``, or the clause names it a target, criterion, bound, tolerance, threshold
  or cap;
* ``period``: a time next to the words substep, sampling, period, reference, cap, interval,
  T_s, data or window is a setting of the model or the data (``sampled at 1 ms``, ``the 5 ms
  cap``), not a compute time;
* ``paper``: the clause (up to a ``;``, a table cell's ``|`` or the sentence's end) quotes the
  paper (``paper's``, ``paper:``, ``the paper reports``; not the paper *preset*);
* ``code``: inside inline code (a literal, an option value);
* ``ALLOWED``: an entry of the list below, an exact excerpt of one line of one file with its
  reason: a model constant or parameter, a scenario setting, a definition, a count of things
  by definition, a unit conversion. An entry that no longer matches a line with a candidate
  fails the test, so the list stays short and true.

Voltages, eigenvalues, error norms and counts carry no unit of this list and are not scanned:
they are properties of the model, several of them checked by the tests (the RK4 error bounds by
``tests/test_physics.py`` and ``tests/test_scale.py``), not measurements of a machine.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
GENERATED = re.compile(r"<!-- generated:[\w.-]+ -->.*?<!-- /generated -->", re.S)
INLINE_CODE = re.compile(r"`[^`\n]*`")

_N = r"\d[\d,  ]*(?:\.\d+)?(?:e[-+]?\d+)?"
NUM = rf"(?<![\w.^/·-])[-+−]?{_N}(?:\s?[–-]\s?{_N})?"
#: (kind, pattern) of a measured figure; each pattern's match is the figure
CANDIDATES = (
    ("compute time", re.compile(rf"{NUM}\s?(?:ns|µs|us|ms)\b")),
    ("duration", re.compile(rf"(?:\b(?:takes?|took|taking|spent|spends|lasts|lasted|about|in|wall)\s+|~){NUM}\s?"
                            rf"(?:s|min|minutes?|seconds?|h|hours?)\b")),
    ("duration", re.compile(rf"{NUM}\s?(?:s|min|minutes?|seconds?)\s+(?:per|to (?:build|install|run|train)|of "
                            rf"(?:training|wall)|wall)\b")),
    ("rate", re.compile(rf"{NUM}\s?[kM]?\s?(?:agent-|env-)?steps/s\b")),
    ("rate", re.compile(rf"{NUM}\s?[kM]?\s?[\w-]*\s(?:per (?:second|CPU-s(?:econd)?))\b")),
    ("magnitude", re.compile(rf"{NUM}\s?[kM](?![\w/])")),
    ("ratio", re.compile(rf"{NUM}\s?[x×](?=\s*(?:$|[),.;:!?]|(?:faster|slower|smaller|larger|more|less|higher|"
                         rf"lower|longer|shorter|cheaper|as|than|over|that|those|the time|Koopman)\b))")),
    ("ratio", re.compile(rf"{NUM}\s+times\s+(?:faster|slower|smaller|larger|higher|lower|more|less|as|those|that)\b")),
    ("memory", re.compile(rf"{NUM}\s?(?:B|kB|KB|MB|GB|KiB|MiB|GiB|bytes)\b")),
    ("percentage", re.compile(rf"{NUM}\s?%")),
)
#: a table header cell whose column holds measured figures
MEASURED_HEADER = re.compile(r"\((?:ns|µs|us|ms|%|MB|GB|V²|s)\b[^)]*\)|agent-steps/s|env-steps/s|\bµs\b")
SETTING_BEFORE = re.compile(r"(?:[=≤≥<>±×]\s*(?:min|max)?\(?|\b(?:min|max)\(|\b(?:at most|at least|targets?|criterion|criteria|"
                            r"bounds?|tolerances?|caps?|thresholds?)\b(?:[^.;]|\.\d){0,40})\s*$")
#: a time that is a period of the model or the data, not a compute time (``1 ms sampling``, ``5 ms cap``)
PERIOD = re.compile(r"\b(?:substeps?|sampl\w*|period|reference|cap|interval|T_s|data|windows?)\b")
SETTING_AFTER = re.compile(r"^\s*(?:[\w-]+\s+){0,2}(?:targets?|criterion|bounds?|caps?|tolerances?|thresholds?)\b")
PAPER = re.compile(r"\b(?:paper's|the paper reports|paper:|the paper\b(?! preset))|\(paper\b(?! preset)[,:]", re.I)

#: (file, exact excerpt of the line, reason): figures that are not measurements
ALLOWED = (
    ("docs/agents.md", "(it ended 10 % above V_ref)",
     "how a rejected training setting failed: the reason for a setting, not a result of the shipped code"),
    ("docs/baselines.md", "0.6 % of V_ref, and so is ±76 V at 12.66 kV", "unit conversion of the paper's ±1 V excitation"),
    ("docs/env_api.md", "a 1 % voltage error, (0.01 × 169.71 V)² = 2.88 V², costs 1", "definition of cost_scale_v2"),
    ("docs/model.md", "(1 % frequency and 2 % voltage deviation at rated power)", "model parameter: the droop gains' definition"),
    ("docs/model.md", "| 5 ms, zero | 5 ms, mixed | 5 ms, random | 10 ms, zero |", "column names: the fixed substeps compared"),
    ("docs/scenarios.md", "20 windows, 25 % for validation) is read by", "scenario setting: the identification split"),
    ("docs/scenarios.md", "heavier loads (1.2–2.0 × base, 10 % off)", "scenario setting: the OOD split's load range"),
    ("docs/scenarios.md", "| preset `tau_s` | 1 µs to 1000 s |", "validation bound of a preset parameter"),
    ("docs/symbols.md", "(0.1 s; 0.01 s in the NMPC comparison; 1 ms for identification)", "the symbol's settings"),
)


@dataclass(frozen=True)
class Figure:
    path: str
    line_no: int
    line: str
    kind: str
    text: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line_no}: {self.kind} {self.text!r} in: {self.line.strip()[:160]}"


def scanned_files() -> list[Path]:
    docs = sorted(p for p in (REPO / "docs").glob("*.md") if p.name != "results.md")
    return [REPO / "README.md", *docs]


def _mask(text: str) -> str:
    """The text with every generated block blanked (line numbers kept)."""
    return GENERATED.sub(lambda m: "\n" * m.group(0).count("\n"), text)


def _table_columns(lines: list[str], k: int) -> list[bool] | None:
    """For a table row at line k: which columns hold measured figures (None if not a table row)."""
    if not lines[k].lstrip().startswith("|"):
        return None
    j = k
    while j > 0 and lines[j - 1].lstrip().startswith("|"):
        j -= 1
    if j + 1 >= len(lines) or not re.match(r"^\s*\|[\s:|-]+\|\s*$", lines[j + 1]) or k <= j + 1:
        return None
    return [bool(MEASURED_HEADER.search(cell)) for cell in _cells(lines[j])]


def _clause(line: str, start: int, end: int) -> str:
    """The clause of ``line`` around [start, end): between separators ``;``, ``|`` or a sentence's end."""
    cuts = [m.end() for m in re.finditer(r"[;|]|\.\s", line[:start])]
    after = re.search(r"[;|]|\.(?:\s|$)", line[end:])
    return line[cuts[-1] if cuts else 0:end + (after.start() if after else len(line) - end)]


def _cells(row: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))]


def candidates(path: str, text: str) -> list[Figure]:
    """Every measured figure of ``text`` outside generated blocks, with no reason to allow it."""
    lines = _mask(text).split("\n")
    out = []
    for k, line in enumerate(lines):
        plain = INLINE_CODE.sub(lambda m: " " * len(m.group(0)), line)  # reason "code"
        found = []
        for kind, pattern in CANDIDATES:
            for m in pattern.finditer(plain):
                if (SETTING_BEFORE.search(plain[:m.start()]) or SETTING_AFTER.match(plain[m.end():])
                        or re.match(r"\s*=", plain[m.end():])):
                    continue  # assigned, bounded, a factor, a target, or the left-hand side of a definition
                if kind == "compute time" and PERIOD.search(plain[max(0, m.start() - 40):m.end() + 25]):
                    continue  # a substep, sampling period or reference step: a setting of the model
                if PAPER.search(_clause(plain, m.start(), m.end())):
                    continue  # quoted as the paper's
                found.append((kind, m.group(0).strip()))
        columns = _table_columns(lines, k)
        if columns:
            for measured, cell in zip(columns, _cells(plain)):
                if measured and re.search(rf"{NUM}", cell) and not SETTING_BEFORE.search(cell) and not PAPER.search(cell):
                    found.append(("table cell", cell))
        if not found:
            continue
        if any(f == path and excerpt in line for f, excerpt, _ in ALLOWED):
            continue
        out += [Figure(path, k + 1, line, kind, t) for kind, t in dict.fromkeys(found)]
    return out


def _scan() -> list[Figure]:
    return [f for p in scanned_files() for f in candidates(str(p.relative_to(REPO)), p.read_text())]


def test_no_measured_figure_is_typed_outside_a_generated_block():
    found = _scan()
    assert not found, "measured figures typed by hand (put them in a generated block of " \
                      "benchmarks/update_docs.py, or delete them):\n" + "\n".join(map(str, found))


def test_every_allow_list_entry_still_allows_a_figure():
    stale = []
    for path, excerpt, reason in ALLOWED:
        text = (REPO / path).read_text()
        lines = [ln for ln in _mask(text).split("\n") if excerpt in ln]
        if not lines:
            stale.append(f"{path}: {excerpt!r} ({reason}) is on no line outside a generated block")
            continue
        allowed = candidates(path, "\n".join(lines))
        bare = candidates("<a file without allow-list entries>", "\n".join(lines))
        if allowed or not bare:
            stale.append(f"{path}: {excerpt!r} ({reason}) allows no candidate")
    assert not stale, "\n".join(stale)


PLANTED = (
    ("a timing", "The lean cycle takes 13.7 µs on this machine.", "compute time"),
    ("a speed-up", "so the DMPC is 3.81x faster than the NMPC here.", "ratio"),
    ("a throughput", "PPO trains at 38,145 agent-steps/s with the shipped settings.", "rate"),
    ("a magnitude", "the vector env reaches 1.26 M on one core.", "magnitude"),
    ("a duration", "The identification took 9–16 s on the shared machine.", "duration"),
    ("a closed-loop result", "One round cuts the final deviation from 0.036 % to 0.004 %.", "percentage"),
    ("a memory figure", "The env holds 20.4 MB for 4096 rows.", "memory"),
    ("a hand-typed table", "| policy | cycle median (µs) |\n|---|---|\n| dmpc | 70 |", "table cell"),
    ("a word ratio", "a 7–12 times smaller steady error", "ratio"),
    ("a figure beside the paper preset", "On the paper preset the lean cycle took 13.7 µs.", "compute time"),
    ("a figure in a shell comment", "```bash\npython benchmarks/bench_envs.py   # about 2-3 min\n```", "duration"),
    ("ours beside the paper's", "The paper reports 0.2098 s per cycle; ours takes 34.1 µs.", "compute time"),
)


@pytest.mark.parametrize("what, text, kind", PLANTED, ids=[p[0] for p in PLANTED])
def test_the_scanner_catches_a_planted_hand_typed_figure(what, text, kind):
    found = candidates("docs/planted.md", f"# page\n\nSome prose.\n{text}\n")
    assert [f.kind for f in found][:1] == [kind], found
    planted = text.split("\n")
    assert 4 <= found[0].line_no < 4 + len(planted)
    assert found[0].text in planted[found[0].line_no - 4]  # the line number points at the figure


ALLOWED_KINDS = (
    ("a setting", "T_s = 0.1 s, H_p = 3 and a box of ±5 %; the substep is at most 5 ms by default ≤ 5 ms."),
    ("a target", "The target is a ratio of at most 1.2 (target ≤ 20 %), the 20 % target."),
    ("the paper's numbers", "The paper reports 0.2098 s per cycle and 0.5700 s for the NMPC (2.72×)."),
    ("an equation", "u_max = 0.1 × 169.71 V, and 23 × 4.35 ms per step; agent-steps/s = 5 × env-steps/s."),
    ("inline code", "run `bench.py --timesteps 1000000 --budget 20ms` to check."),
    ("a version number", "Python 3.11, numpy 2.4.6, osqp 1.1.3, section 4.2, inverter 5, 14 buses."),
    ("a model constant", "L = 2.47 mH, P_ref = 10 kW, Q_ref = 5 kvar, 3 kW + 1.5 kvar, 120 V rms, 60 Hz."),
    ("a generated block", "<!-- generated:x -->\nThe cycle takes 13.7 µs (4.1x, 38 k).\n<!-- /generated -->"),
)


@pytest.mark.parametrize("what, text", ALLOWED_KINDS, ids=[a[0] for a in ALLOWED_KINDS])
def test_the_scanner_passes_the_allowed_kinds(what, text):
    assert candidates("docs/planted.md", f"# page\n\n{text}\n") == []


def test_an_allow_list_entry_allows_only_its_own_line_of_its_own_file():
    line = "a past run (it ended 10 % above V_ref) and 12 % elsewhere"
    assert candidates("docs/agents.md", line) == []
    assert [f.text for f in candidates("docs/model.md", line)] == ["10 %", "12 %"]
