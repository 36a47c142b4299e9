"""Regenerate every result of the paper this project can, end to end, with a report next to the paper's.

:func:`reproduce` collects the identification data from the simulator, fits and validates the
per-inverter Koopman models afresh (:func:`baselines.koopman.identify`), runs the closed-loop
experiments with those models, and writes into ``out``:

* ``figures/*.png``, one per item below (none with ``plots=False``, ``mg-eval reproduce --no-plots``);
* ``runs/*.csv``, the per-step signals of every closed-loop run (columns as ``mg-eval run``);
* ``results.json``, every number of the report;
* ``report.md``, each figure and number beside the paper's.

Items, in the paper's order (labels are the paper's figure and table labels):

(a) identification data of inverter 1 (Fig. DataInverterOne);
(b) Koopman prediction vs measurement per inverter on a held-out window (Fig. Koopmaneachinverter);
(c) eigenvalues of every A in the unit circle (Fig. unitcircle);
(d) prediction error over the first 0.5 s (Fig. errorgenerator1; paper: below 1 %);
(e) load step, (f) line switching, (g) communication-graph change: voltages, MPC signals u and
    reactive powers per inverter, Koopman-DMPC with droop as reference (Figs. loadchange*,
    2linechange*, 3graphchange*), with metrics tables;
(h) Koopman-DMPC vs NMPC on ``nmpc_compare`` in matched pairs, ``koopman-dmpc`` / ``nmpc`` and
    ``koopman-dmpc-paper`` / ``nmpc-paper``, with ``koopman-dmpc-exchange`` beside them (Table
    algorithmcompa, Figs. mpcComparisonNL and comparisonKNL);
(i) the horizon sweep H_p = 2, 5, 10, 15, 20 (Fig. differenthorizon);
(j) every shipped grid (:mod:`baselines.reports.grids`), (k) faults (:mod:`baselines.reports.faults`),
    both not in the paper.

This module runs the items in order and times them; the items are computed in
:mod:`baselines.reports.paper_models` ((a)-(d)) and :mod:`baselines.reports.paper_closed_loop`
((e)-(i)), drawn by :mod:`baselines.reports.plots` and written by :mod:`baselines.reports.paper_text`.
It reaches ``mg-eval reproduce`` as the report ``paper`` of the entry-point group
``mg_envs.reports`` (:func:`paper_report`) and never imports the CLI. The long parts show tqdm
progress bars.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from baselines.reports import paper_text as text
from baselines.reports.faults import fault_results_section
from baselines.reports.grids import grid_results_section
from baselines.reports.paper_closed_loop import item_horizons, item_nmpc, item_scenario
from baselines.reports.paper_models import (
    identify_models, item_eigenvalues, item_fit, item_identification, item_prediction_error,
)
from baselines.reports.paper_run import RunContext
from baselines.reports.settings import CLOSED_LOOP_PERIOD_S, SCENARIO_KEYS, ReproduceSettings, fit_label
from mg_envs.evaluation.output import write_json

#: The stages of :func:`reproduce`, in order, with what each line of progress calls them.
STAGES = {
    "identification": "identification data and Koopman fits", "a": "(a) identification data",
    "b": "(b) Koopman fit per inverter", "c": "(c) eigenvalues", "d": "(d) prediction error",
    "e": "(e) load step", "f": "(f) line switching", "g": "(g) communication-graph change",
    "h": "(h) Koopman-DMPC vs NMPC", "i": "(i) horizon sweep", "j": "(j) every shipped grid",
    "k": "(k) faults",
}


class _Progress:
    """The reproduction's progress on stderr: a bar over :data:`STAGES` whose postfix shows the
    stage running and its latest step (the long sections (j) and (k) report each grid, policy
    and scenario there), and one line per finished stage with its time. Silent with
    ``progress=False``."""

    def __init__(self, progress: bool):
        self.bar = None
        self.current = ""
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(STAGES), desc="reproduce", unit="section", dynamic_ncols=True)

    def start(self, key: str) -> None:
        self.current = STAGES[key]
        self.status("")

    def status(self, message: str) -> None:
        """Show ``message`` (a step of the running stage) beside the bar."""
        if self.bar is not None:
            message = re.sub(r"^\w+ results: ", "", message)  # the sections' own prefix
            line = f"{self.current}: {message}" if message else self.current
            self.bar.set_postfix_str(line if len(line) <= 70 else line[:67] + "...")

    def done(self, key: str, seconds: float) -> None:
        if self.bar is None:
            return
        self.bar.write(f"reproduce: {STAGES[key]} done ({seconds:.1f} s)", file=sys.stderr)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def reproduce(out, settings: ReproduceSettings | None = None, *, progress: bool = True,
              log: Callable[[str], None] = print, report: str | Path | None = None, plots: bool = True) -> Path:
    """Run every item of the module docstring into ``out``; returns the path of the report.

    ``plots=False`` writes no figures (and needs no matplotlib): the report keeps every table and
    number, without the figure links.

    ``report`` is where the Markdown report goes (default ``out/report.md``); its figure links
    are relative to it (``mg-eval reproduce --out docs/results --report docs/results.md``
    regenerates the checked-in docs/results.md).
    """
    t0 = time.perf_counter()
    settings = settings or ReproduceSettings()
    out = Path(out)
    ctx = RunContext(settings, out, Path(report) if report is not None else out / "report.md", progress=progress,
                     log=log, plots=plots)
    ctx.report.parent.mkdir(parents=True, exist_ok=True)
    if plots:
        ctx.figures.mkdir(parents=True, exist_ok=True)
    ctx.runs.mkdir(parents=True, exist_ok=True)
    bar = _Progress(progress)
    sections = []
    timings = {}

    def stage(key: str, run: Callable[[], object]):
        t = time.perf_counter()
        bar.start(key)
        value = run()
        timings[key + "_s" if key != "identification" else "identification_and_fits_s"] = time.perf_counter() - t
        bar.done(key, time.perf_counter() - t)
        return value

    try:
        data, bundles, amp, nmpc_dt = stage("identification", lambda: identify_models(ctx))
        ctx.results["fits"] = {fit_label(*k): {"observables": k[0], "control_period_s": k[1],
                                               "validation": b.validation} for k, b in bundles.items()}
        sections.append(stage("a", lambda: text.identification_section(item_identification(ctx, data, amp))))
        sections.append(stage("b", lambda: text.fit_section(item_fit(ctx, data, bundles))))
        sections.append(stage("c", lambda: text.eigenvalues_section(item_eigenvalues(ctx, bundles))))
        sections.append(stage("d", lambda: text.prediction_error_section(item_prediction_error(ctx, data, bundles))))
        closed_loop = bundles[("paper+const", CLOSED_LOOP_PERIOD_S)]
        for scenario, key in SCENARIO_KEYS.items():
            sections.append(stage(key, lambda sc=scenario, k=key: text.scenario_section(
                k, item_scenario(ctx, sc, closed_loop))))
        sections.append(stage("h", lambda: text.nmpc_section(item_nmpc(ctx, bundles[("paper+const", nmpc_dt)],
                                                                       nmpc_dt))))
        sections.append(stage("i", lambda: text.horizons_section(item_horizons(ctx, closed_loop))))
        section, ctx.results["j_grids"] = stage("j", lambda: grid_results_section(
            ctx.figures, ctx.runs, ctx.report.parent, seed=settings.seed, quick=settings.quick, plots=plots,
            log=bar.status))
        sections.append(section)
        section, ctx.results["k_faults"] = stage("k", lambda: fault_results_section(
            ctx.figures, ctx.runs, ctx.report.parent, seed=settings.seed, quick=settings.quick, plots=plots,
            log=bar.status))
        sections.append(section)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    ctx.results["settings"] = asdict(settings)
    ctx.results["timings_s"] = {**timings, "total_s": elapsed}
    write_json(out / "results.json", ctx.results)
    path = text.write_report(ctx.report, settings, ctx.results, sections, elapsed, plots=plots)
    n_fig = sum(len(sec.figures) for sec in sections) if plots else 0
    log(f"reproduce: {n_fig} figures and results.json in {out}, report {ctx.report} ({elapsed:.1f} s)")
    return path


def paper_report(request) -> Path:
    """The paper's results: Koopman identification and fits, closed-loop scenarios, NMPC, horizons, every grid.

    The ``mg_envs.reports`` entry point of ``mg-eval reproduce``: runs :func:`reproduce` with the
    settings of ``request`` (a :class:`mg_envs.evaluation.ReportRequest`); returns the report's path.
    """
    settings = ReproduceSettings.make(preset=request.preset, quick=request.quick, physics=request.physics,
                                      seed=request.seed)
    return reproduce(request.out, settings, progress=request.progress, log=request.log, report=request.report,
                     plots=request.plots)
