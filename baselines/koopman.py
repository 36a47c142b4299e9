"""Koopman models of the inverters: identification, validation report, shipped model files.

One EDMD-with-inputs model per inverter, on the local state x = [V_i, Vbar_i] (own voltage and
the mean of the communication neighbours', V) with input u_i (V), identified from the
``identification`` scenario resampled to the controller's period (paper section 4.2).

Regenerate the shipped files with::

    python -m baselines.koopman --preset paper --preset stressed        # the paper's grid
    python -m baselines.koopman --grid small6 --preset paper             # any other grid

Bundles are keyed by grid, preset and observable set (:func:`bundle_filename`); the paper grid's
keep their short names. On grids other than the paper's the data are sampled directly at the
controller's period and the number of windows shrinks with the grid (:func:`default_n_windows`):
each window is one simulation of the whole grid and gives every inverter its own local data, so
identification at 1000 inverters costs a few simulated windows, not 1000 fits of the grid.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from baselines.edmd import EDMDc, ModelFormatError, multi_step_error, one_step_error, snapshot_pairs
from baselines.identification import IdentificationData, collect_identification_data
from baselines.observables import N_STATE
from mg_envs import validate as check
from mg_envs.errors import did_you_mean
from mg_envs.sim.physics import PHYSICS

BUNDLE_FORMAT_VERSION = 1
#: Identification input range per preset (V). The paper excites +-1 V; the stressed grid needs
#: inputs up to about 10 V to restore its voltages, so its models see +-10 V.
EXCITATION_V = {"paper": 1.0, "stressed": 10.0}
OBSERVABLE_SETS = ("paper", "paper+const")
#: The grid whose bundles keep the short file names of the first release.
PAPER_GRID = "ieee14_paper"
#: On other grids, windows per identification: enough for about this many inverter-windows.
INVERTER_WINDOWS = 400
MIN_WINDOWS, MAX_WINDOWS = 4, 20


def excitation_amplitude(preset: str) -> float:
    """Identification input range (V) of a preset: :data:`EXCITATION_V`, else 1 V (the paper's)."""
    return EXCITATION_V.get(preset, 1.0)


def default_n_windows(n_inverters: int) -> int:
    """Identification windows for a grid of ``n_inverters``: 20 up to 20 inverters, 4 from 100 on."""
    return int(min(MAX_WINDOWS, max(MIN_WINDOWS, math.ceil(INVERTER_WINDOWS / max(n_inverters, 1)))))


@dataclass
class KoopmanBundle:
    """The per-inverter models of one grid, preset and observable set, with how they were made."""

    models: list[EDMDc]
    preset: str
    physics: str
    observables: str
    control_period_s: float
    excitation_v: float
    seed: int
    n_windows: int
    validation: dict
    grid: str = PAPER_GRID
    #: the communication graph of the identification data (1-based inverter pairs; Vbar was its mean)
    comm_edges: tuple[tuple[int, int], ...] | None = None

    def to_dict(self) -> dict:
        extra = {} if self.comm_edges is None else {"comm_edges": [list(e) for e in self.comm_edges]}
        return {
            "format_version": BUNDLE_FORMAT_VERSION, "kind": "mg_envs.koopman_bundle",
            "grid": self.grid, "preset": self.preset, "physics": self.physics, "observables": self.observables,
            "control_period_s": self.control_period_s, "excitation_v": self.excitation_v,
            "seed": self.seed, "n_windows": self.n_windows, "validation": self.validation,
            **extra, "models": [m.to_dict() for m in self.models],
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "KoopmanBundle":
        if not isinstance(data, dict) or data.get("kind") != "mg_envs.koopman_bundle":
            raise ModelFormatError(f"{source}: not a Koopman model bundle (expected kind 'mg_envs.koopman_bundle')")
        if isinstance(data.get("format_version"), bool) or data.get("format_version") != BUNDLE_FORMAT_VERSION:
            raise ModelFormatError(
                f"{source}: format_version {data.get('format_version')!r}; this mg-envs reads {BUNDLE_FORMAT_VERSION}. "
                "Regenerate it with: python -m baselines.koopman"
            )
        for key in ("preset", "physics", "observables", "control_period_s", "models"):
            if key not in data:
                raise ModelFormatError(f"{source}: missing field {key!r}")
        try:
            fields = _bundle_fields(data)
        except ModelFormatError as exc:
            raise ModelFormatError(f"{source}: {exc}") from None
        models = []
        for i, m in enumerate(fields.pop("models")):
            try:
                models.append(EDMDc.from_dict(m))
            except ModelFormatError as exc:
                raise ModelFormatError(f"{source}: models[{i}] (inverter_{i + 1}): {exc}") from None
            if (models[-1].n_x, models[-1].n_u) != (N_STATE, 1):
                raise ModelFormatError(
                    f"{source}: models[{i}] (inverter_{i + 1}) has n_x={models[-1].n_x}, n_u={models[-1].n_u}; "
                    f"expected n_x={N_STATE} (V_i and the neighbour mean) and n_u=1 (the inverter's input)"
                )
        return cls(models, **fields)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path


def _bundle_fields(data: dict) -> dict:
    """The fields of a bundle file besides its models, each checked (ModelFormatError names it)."""
    E = ModelFormatError
    edges = data.get("comm_edges")
    if edges is not None:
        edges = tuple(check.pair(e, f"comm_edges[{k}]", E, whole=True, minimum=1)
                      for k, e in enumerate(check.sequence(edges, "comm_edges", E, "[[1, 2], [2, 3]]")))
    return {
        "models": check.sequence(data["models"], "models", E, "[{...}, ...] (one model per inverter)", non_empty=True),
        "preset": check.string(data["preset"], "preset", E),
        "physics": check.string(data["physics"], "physics", E, choices=PHYSICS),
        "observables": check.string(data["observables"], "observables", E),
        "control_period_s": check.number(data["control_period_s"], "control_period_s", E, positive=True, unit="s"),
        "excitation_v": check.number(data.get("excitation_v", 1.0), "excitation_v", E, minimum=0.0, unit="V"),
        "seed": check.integer(data.get("seed", 0), "seed", E, maximum=2**63 - 1),
        "n_windows": check.integer(data.get("n_windows", 0), "n_windows", E),
        "validation": check.mapping(data.get("validation", {}), "validation", E, '{"horizon_s": 0.5, ...}'),
        "grid": check.string(data.get("grid", PAPER_GRID), "grid", E),
        "comm_edges": edges,
    }


def grid_identification_options(grid=None, control_period_s: float = 0.1) -> dict:
    """Keywords of :func:`identify` for ``grid``: none on the paper grid (1 ms, 20 windows, as its
    shipped files), else ``grid``, sampling at ``control_period_s`` and :func:`default_n_windows`."""
    from mg_envs.grids.grid_io import load_grid

    grid_obj = load_grid(grid)
    if grid_obj.name == PAPER_GRID:
        return {}
    return {"grid": grid_obj, "sample_period_s": float(control_period_s),
            "n_windows": default_n_windows(grid_obj.n_inverters)}


def bundle_filename(preset: str, observables: str, grid: str | None = None) -> str:
    """File name of the bundle of ``grid`` (default: the paper's), ``preset`` and ``observables``."""
    obs = observables.replace('+', '_')
    if grid is None or grid == PAPER_GRID:
        return f"koopman_{preset}_{obs}.json"
    return f"koopman_{grid}_{preset}_{obs}.json"


def identify_command(grid: str | None, preset: str) -> str:
    """The shell command that writes the shipped bundles of ``grid`` and ``preset``."""
    where = "" if grid is None or grid == PAPER_GRID else f" --grid {grid}"
    return f"python -m baselines.koopman{where} --preset {preset}"


def load_bundle(preset_or_path: str | None = "paper", observables: str = "paper+const",
                grid: str | None = None) -> KoopmanBundle:
    """A shipped bundle by preset name and grid (default: the paper grid), or any bundle file by path.

    ``grid`` is any name :func:`mg_envs.grid.load_grid` takes (files are named by the grid's own
    name); ``preset_or_path=None`` is the grid's default preset.
    """
    if grid is not None or preset_or_path is None:
        from mg_envs.grids.grid_io import load_grid
        from mg_envs.grids.presets import get_preset

        grid_obj = load_grid(grid)
        grid = grid_obj.name if grid is not None else None
        if preset_or_path is None:
            preset_or_path = get_preset(None, grid_obj).name
    text = str(preset_or_path)
    if text.endswith(".json") or Path(text).is_file():
        path = Path(text)
        if not path.is_file():
            raise FileNotFoundError(f"Koopman model file {path} does not exist")
        return KoopmanBundle.from_dict(check.read_json(path, "Koopman model file", ModelFormatError), str(path))
    else:
        if observables not in OBSERVABLE_SETS:
            raise ValueError(f"observables={observables!r}{did_you_mean(observables, OBSERVABLE_SETS)}; "
                             f"shipped sets are {OBSERVABLE_SETS}")
        name = bundle_filename(text, observables, grid)
        res = resources.files("baselines") / "data" / name
        if not res.is_file():
            on = "the paper grid" if grid is None or grid == PAPER_GRID else f"grid {grid!r}"
            raise FileNotFoundError(
                f"no shipped Koopman models for {on} with preset {text!r} ({name}); "
                f"fit them with: {identify_command(grid, text)}"
            )
        return KoopmanBundle.from_dict(check.read_json(Path(str(res)), "Koopman model file", ModelFormatError), name)


def fit_models(data: IdentificationData, observables: str = "paper+const", ridge: float = 0.0,
               method: str = "scaled") -> list[EDMDc]:
    """One :class:`EDMDc` per inverter on the windows of ``data`` (``method``: see ``EDMDc``)."""
    models = []
    for i in range(data.v.shape[2]):
        xs, us = data.local(i)
        X, U, Y = snapshot_pairs(xs, us)
        models.append(EDMDc(observables, ridge=ridge, method=method).fit(X, U, Y))
    return models


def validation_report(models: list[EDMDc], val: IdentificationData, horizon_s: float = 0.5) -> dict:
    """One-step and multi-step errors on held-out windows, eigenvalues, spectral radius, per inverter.

    The multi-step error starts at every sample of every window (a sliding open-loop prediction
    over ``horizon_s``), mirroring the paper's "error below 1 % over the first 0.5 s".
    """
    n_steps = max(1, int(round(horizon_s / val.dt_s)))
    out = {"horizon_s": horizon_s, "inverters": []}
    for i, model in enumerate(models):
        xs, us = val.local(i)
        X, U, Y = snapshot_pairs(xs, us)
        one = one_step_error(model, X, U, Y)
        worst_rel = np.zeros(n_steps + 1)
        rel_sum = np.zeros(n_steps + 1)
        abs_sum = np.zeros(n_steps + 1)
        count = 0
        for x, u in zip(xs, us):
            for s in range(0, x.shape[0] - n_steps - 1, max(1, n_steps // 2)):
                err = multi_step_error(model, x[s:], u[s:], n_steps)
                worst_rel = np.maximum(worst_rel, err.rel_error_pct[:, 0])
                abs_sum += err.abs_error[:, 0]
                rel_sum += err.rel_error_pct[:, 0]
                count += 1
        eig = model.eigenvalues()
        out["inverters"].append({
            "agent": f"inverter_{i + 1}",
            "one_step_rmse_v": float(np.sqrt(np.mean(one.abs_error[:, 0] ** 2))),
            "one_step_max_rel_pct": float(np.max(one.rel_error_pct[:, 0])),
            "multi_step_mean_abs_v": (abs_sum / max(count, 1)).tolist(),
            "multi_step_mean_rel_pct": (rel_sum / max(count, 1)).tolist(),
            "multi_step_max_rel_pct": worst_rel.tolist(),
            "eigenvalues_re": eig.real.tolist(),
            "eigenvalues_im": eig.imag.tolist(),
            "spectral_radius": float(model.spectral_radius()),
        })
    return out


def identify(preset: str = "paper", observables: str = "paper+const", *, physics: str = "phasor",
             control_period_s: float = 0.1, seed: int = 0, n_windows: int | None = None,
             excitation_v: float | None = None, progress: bool = False,
             data: IdentificationData | None = None, method: str = "scaled", grid=None,
             sample_period_s: float | None = None) -> KoopmanBundle:
    """Collect (or take) identification data, resample, split, fit and validate: one bundle.

    ``method`` is the EDMD least-squares fit (``"scaled"`` or ``"pinv"``, see ``EDMDc``).
    ``grid`` is any grid :func:`mg_envs.grid.load_grid` takes (default: the paper's);
    ``sample_period_s`` is passed to :func:`collect_identification_data` (None: 1 ms).
    ``preset=None`` is the grid's default preset. The input range is ``excitation_v``, else
    :data:`EXCITATION_V` on the paper grid, else the grid's own identification scenario's.
    """
    amp = excitation_v
    if amp is None and (grid is None or getattr(grid, "name", grid) == PAPER_GRID):
        amp = excitation_amplitude(preset)
    if data is None:
        data = collect_identification_data(preset, physics, seed=seed, n_windows=n_windows,
                                           amplitude_v=amp, progress=progress, grid=grid,
                                           sample_period_s=sample_period_s)
    from mg_envs.scenarios import load_scenario

    excitation = load_scenario("identification").excitation
    fit_set, val_set = data.resample(control_period_s).split(excitation.validation_fraction)
    models = fit_models(fit_set, observables, method=method)
    report = validation_report(models, val_set)
    return KoopmanBundle(models, data.preset, data.physics, observables, control_period_s, data.excitation_v,
                         seed, data.n_windows, report, data.grid, _edges(data.adjacency))


def _edges(adjacency: np.ndarray) -> tuple[tuple[int, int], ...]:
    rows, cols = np.nonzero(np.triu(adjacency, 1))
    return tuple((int(a) + 1, int(b) + 1) for a, b in zip(rows, cols))


def write_bundles(grid: str | None = None, preset: str | None = None, observables=OBSERVABLE_SETS, *,
                  seed: int = 0, n_windows: int | None = None, sample_period_s: float | None = None,
                  control_period_s: float = 0.1, out: str | Path | None = None,
                  progress: bool = False, log=print) -> list[Path]:
    """Identify the models of one grid and preset once and write one bundle per observable set.

    On the paper grid the data keep the 1 ms sampling and 20 windows of the shipped files; on
    any other grid they are sampled at ``control_period_s`` over :func:`default_n_windows`
    windows unless ``sample_period_s`` / ``n_windows`` say otherwise. ``preset=None`` is the
    grid's default preset. The input range is :data:`EXCITATION_V` on the paper grid and the
    grid's own identification scenario's elsewhere (scaled to its voltage level).
    """
    from mg_envs.grids.grid_io import load_grid

    grid_obj = load_grid(grid)
    paper_grid = grid_obj.name == PAPER_GRID
    if not paper_grid:
        sample_period_s = control_period_s if sample_period_s is None else sample_period_s
        n_windows = default_n_windows(grid_obj.n_inverters) if n_windows is None else n_windows
    out = Path(str(resources.files("baselines") / "data")) if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if paper_grid and preset is None:
        preset = "paper"
    data = collect_identification_data(preset, seed=seed, n_windows=n_windows, grid=grid_obj,
                                       amplitude_v=excitation_amplitude(preset) if paper_grid else None,
                                       progress=progress, sample_period_s=sample_period_s)
    t_data = time.perf_counter() - t0
    paths = []
    for obs in observables:
        t1 = time.perf_counter()
        bundle = identify(data.preset, obs, seed=seed, data=data, control_period_s=control_period_s)
        path = bundle.save(out / bundle_filename(data.preset, obs, grid_obj.name))
        radii = np.array([inv["spectral_radius"] for inv in bundle.validation["inverters"]])
        err = np.array([inv["multi_step_mean_rel_pct"][-1] for inv in bundle.validation["inverters"]])
        log(f"{path}: {len(bundle.models)} inverters, {data.n_windows} windows; spectral radius "
            f"{radii.min():.4f}..{radii.max():.4f}, mean error after 0.5 s {err.min():.3g}..{err.max():.3g} %; "
            f"data {t_data:.1f} s, fit and validation {time.perf_counter() - t1:.1f} s")
        paths.append(path)
    return paths


def main(argv=None) -> int:
    from mg_envs.grids.grid_io import shipped_grids

    parser = argparse.ArgumentParser(prog="python -m baselines.koopman",
                                     description="Fit the per-inverter Koopman models of a grid and write the "
                                                 "bundle files the Koopman-DMPC loads.")
    parser.add_argument("--grid", action="append", metavar="NAME",
                        help=f"grid(s): a shipped name ({', '.join(shipped_grids())}), 'all' for every shipped "
                             "grid, or a grid JSON file (default: the paper grid)")
    parser.add_argument("--preset", action="append", metavar="P",
                        help="preset(s) to fit (default: paper and stressed on the paper grid, the grid's "
                             "default preset elsewhere)")
    parser.add_argument("--observables", action="append", choices=OBSERVABLE_SETS, help="observable set(s) (default: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-windows", type=int, default=None, metavar="W",
                        help="identification windows (default: 20 on the paper grid, fewer on larger grids)")
    parser.add_argument("--sample-period", type=float, default=None, metavar="S",
                        help="sampling period of the data in s (default: 1 ms on the paper grid, the "
                             "controller's 0.1 s elsewhere)")
    parser.add_argument("--out", type=Path, default=Path(str(resources.files("baselines") / "data")))
    args = parser.parse_args(argv)
    grids = args.grid or [PAPER_GRID]
    if "all" in grids:
        grids = shipped_grids()
    for grid in grids:
        presets = args.preset or (sorted(EXCITATION_V) if grid == PAPER_GRID else [None])
        for preset in presets:
            try:
                write_bundles(grid, preset, args.observables or OBSERVABLE_SETS, seed=args.seed,
                              n_windows=args.n_windows, sample_period_s=args.sample_period, out=args.out,
                              progress=True)
            except ValueError as exc:  # GridError, PresetError, ScenarioError and bad numbers
                parser.error(" ".join(str(exc).split()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
