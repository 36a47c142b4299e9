"""baselines.reports: the reports of ``mg-eval reproduce``, each a plugin of the entry-point group
``mg_envs.reports``.

One job: turn the controllers of :mod:`baselines` into reports: run them, draw the figures and
write the Markdown and the numbers. The reports (``pyproject.toml`` registers them):

* ``paper`` (:func:`baselines.reports.paper.paper_report`): the paper reproduction, items (a)-(k):
  :mod:`~baselines.reports.paper` runs the items in order, :mod:`~baselines.reports.paper_models`
  and :mod:`~baselines.reports.paper_closed_loop` compute them, :mod:`~baselines.reports.plots`
  draws them, :mod:`~baselines.reports.paper_text` writes them, with the settings and the paper's
  numbers in :mod:`~baselines.reports.settings` and the shared run state in
  :mod:`~baselines.reports.paper_run`;
* ``grids`` (:func:`baselines.reports.grids.grids_report`): every shipped grid, item (j);
* ``faults`` (:func:`baselines.reports.faults.faults_report`): every controller under faults, item (k).

:mod:`~baselines.reports.markdown` holds what they share (sections, tables, a section written
between its markers) and :mod:`~baselines.reports.check` compares a fresh ``results.json`` with a
committed one (``python -m baselines.reports.check``).

May import the controllers and identification of :mod:`baselines`, and of mg_envs only public
names: no module or name that begins with an underscore (``mg_envs.evaluation``,
``mg_envs.policy``, ``mg_envs.scenarios``, ``mg_envs.grids``...). Nothing in :mod:`baselines`
outside this package imports it; it imports neither ``agents`` nor torch (the shipped PPO
checkpoints are reached through the installed checkpoint loader). Checked by ``tests/test_layers.py``.
"""
