"""A report section as data, Markdown tables, and a section written into a report between markers.

Every report of :mod:`baselines.reports` builds :class:`Section` values; the paper report writes
them into one document (:func:`baselines.reports.paper_text.write_report`). A section that is also
a report of its own (``mg-eval reproduce grids``, ``mg-eval reproduce faults``) has a marker name:
its block is written between ``<!-- NAME -->`` and ``<!-- /NAME -->`` both in the paper report and
by :func:`write_section`, so that rerunning it alone replaces its own block of a longer document
and nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Section:
    """One section of a report.

    Attributes:
        key: its item letter (``a`` ... ``k``).
        title: the heading, without ``##``.
        paper: what the paper says about it (one line, printed in italics or bold above the body).
        body: Markdown lines.
        figures: links to its figures, relative to the report.
        marker: the name of its block markers (None: no markers).
    """

    key: str
    title: str
    paper: str
    body: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)
    marker: str | None = None

    def lines(self, *, plots: bool = True) -> list[str]:
        """The section as Markdown lines (heading, the paper's claim, body), within its markers;
        without figure links when ``plots`` is False."""
        body = self.body if plots else [ln for ln in self.body if not ln.startswith("![")]
        text = [f"## {self.title}", "", f"**Paper:** {self.paper}", "", *body]
        if self.marker is None:
            return text
        mark, end = markers(self.marker)
        return [mark, *text, end]


def md_table(header: list, rows: list[list]) -> list[str]:
    """Markdown table lines: floats to 4 significant digits, NaN as ``-``, +inf as ``never``."""
    def cell(x):
        if isinstance(x, float):
            if math.isnan(x):
                return "-"
            if math.isinf(x):
                return "never" if x > 0 else "-inf"
            return f"{x:.4g}"
        return str(x).replace("|", "\\|")  # a bare pipe would split the Markdown cell

    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return lines


def markers(name: str) -> tuple[str, str]:
    """The comments that open and close the block of the section report ``name``."""
    return f"<!-- {name} -->", f"<!-- /{name} -->"


def write_section(report: Path, section: Section) -> None:
    """Put ``section`` into ``report`` between its markers: the block there is replaced, or appended
    when the report has none (a missing report is created)."""
    if section.marker is None:
        raise ValueError(f"section {section.key!r} has no marker name; expected one to write it into a report")
    mark, end = markers(section.marker)
    block = section.lines()
    report = Path(report)
    text = report.read_text() if report.exists() else ""
    if mark in text and end in text:
        head, rest = text.split(mark, 1)
        text = head + "\n".join(block) + rest.split(end, 1)[1]
    else:
        text = (text.rstrip("\n") + "\n\n" if text.strip() else "") + "\n".join(block) + "\n"
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(text)


def section_report(request, name: str, section, *, what: str) -> Path:
    """Run one report section as a report of its own (a ``mg_envs.reports`` plugin's body).

    ``section(figures_dir, signals_dir, report_dir, seed=, quick=, plots=, log=)`` returns
    ``(Section, numbers)``; ``request`` is the :class:`mg_envs.evaluation.ReportRequest`. Figures go
    to ``OUT/figures``, signals to ``OUT/runs``, the numbers to ``OUT/NAME.json`` and the section
    between its markers in the report (default ``OUT/NAME.md``; an existing report keeps everything
    outside that block). ``what`` says which presets and physics the section
    runs: it takes neither ``--preset`` nor ``--physics``, and refuses them rather than ignore them.
    """
    from mg_envs.evaluation import UsageError, write_json

    if request.preset != "paper" or request.physics != "phasor":
        raise UsageError(f"the {name} report runs {what}; it takes no --preset or --physics "
                         f"(got --preset {request.preset} --physics {request.physics}): leave them out")
    out = Path(request.out)
    report = Path(request.report) if request.report is not None else out / f"{name}.md"
    figures, runs = out / "figures", out / "runs"
    if request.plots:
        figures.mkdir(parents=True, exist_ok=True)
    runs.mkdir(parents=True, exist_ok=True)
    sec, numbers = section(figures, runs, report.parent, seed=request.seed, quick=request.quick,
                           plots=request.plots, log=request.log)
    write_json(out / f"{name}.json", numbers)
    write_section(report, sec)
    request.log(f"{name} report: {report}, {out / f'{name}.json'}")
    return report
