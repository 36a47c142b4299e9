"""What every item of the paper report shares while it runs: the settings, the folders, the numbers.

:class:`RunContext` is handed to each item's computing function (:mod:`baselines.reports.paper_models`,
:mod:`baselines.reports.paper_closed_loop`): it holds :class:`~baselines.reports.settings.ReproduceSettings`,
where figures and per-step signals go, the ``results`` dict that becomes ``results.json``, and
whether figures are drawn; it also runs episodes with the report's seed, preset and physics.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from baselines.reports.settings import ReproduceSettings
from mg_envs.evaluation.output import write_signals


@dataclass
class RunContext:
    """One run of the paper report.

    Attributes:
        settings: what the run covers.
        out: the output folder; ``figures`` and ``runs`` (per-step CSV signals) lie inside it.
        report: where the Markdown report goes; every link is relative to its folder.
        progress: tqdm bars for the long loops.
        log: prints a note for the user.
        plots: draw figures (False: no figures and no matplotlib).
        results: every number of the report, by item (written as ``results.json``).
    """

    settings: ReproduceSettings
    out: Path
    report: Path
    progress: bool = True
    log: Callable[[str], None] = print
    plots: bool = True
    results: dict = field(default_factory=dict)

    @property
    def figures(self) -> Path:
        return self.out / "figures"

    @property
    def runs(self) -> Path:
        return self.out / "runs"

    def link(self, path: Path) -> str:
        """``path`` relative to the report's folder, with forward slashes (a Markdown link)."""
        return Path(os.path.relpath(path, self.report.parent)).as_posix()

    def plot(self, draw: Callable, *args, **kwargs) -> None:
        """Draw a figure with ``draw(*args, **kwargs)`` unless figures are off (``plots=False``)."""
        if self.plots:
            draw(*args, **kwargs)

    def fig(self, name: str) -> tuple[Path, str]:
        """The figure's path and its link relative to the report."""
        path = self.figures / name
        return path, self.link(path)

    def bar(self, iterable, desc: str, total: int | None = None):
        """``iterable`` with a tqdm progress bar when progress is on."""
        if not self.progress:
            return iterable
        from tqdm.auto import tqdm

        return tqdm(iterable, desc=desc, total=total, leave=False)

    def save_run(self, traj, name: str) -> str:
        """Write the per-step signals of ``traj`` to ``runs/NAME.csv``; returns its link."""
        path = self.runs / f"{name}.csv"
        write_signals(traj, path)
        return self.link(path)

    def rollout(self, policy, scenario, max_cycles: int | None, progress: bool = False):
        """One episode of ``policy`` on ``scenario`` with the run's seed, preset and physics."""
        from mg_envs.policy import rollout

        s = self.settings
        return rollout(policy, seed=s.seed, progress=progress and self.progress, scenario=scenario,
                       preset=s.preset, physics=s.physics, max_cycles=max_cycles)
