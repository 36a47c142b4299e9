"""Koopman models of the inverters: identification, validation report, shipped model files.

One EDMD-with-inputs model per inverter, on the local state x = [V_i, Vbar_i] (own voltage and
the mean of the communication neighbours', V) with input u_i (V), identified from the
``identification`` scenario resampled to the controller's period (paper section 4.2).

Regenerate the shipped files with::

    python -m baselines.koopman --preset paper --preset stressed
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from baselines.edmd import EDMDc, ModelFormatError, multi_step_error, one_step_error, snapshot_pairs
from baselines.identification import IdentificationData, collect_identification_data
from mg_envs.errors import did_you_mean

BUNDLE_FORMAT_VERSION = 1
#: Identification input range per preset (V). The paper excites +-1 V; the stressed grid needs
#: inputs up to about 10 V to restore its voltages, so its models see +-10 V.
EXCITATION_V = {"paper": 1.0, "stressed": 10.0}
OBSERVABLE_SETS = ("paper", "paper+const")


@dataclass
class KoopmanBundle:
    """The per-inverter models of one preset and observable set, with how they were made."""

    models: list[EDMDc]
    preset: str
    physics: str
    observables: str
    control_period_s: float
    excitation_v: float
    seed: int
    n_windows: int
    validation: dict

    def to_dict(self) -> dict:
        return {
            "format_version": BUNDLE_FORMAT_VERSION, "kind": "mg_envs.koopman_bundle",
            "preset": self.preset, "physics": self.physics, "observables": self.observables,
            "control_period_s": self.control_period_s, "excitation_v": self.excitation_v,
            "seed": self.seed, "n_windows": self.n_windows, "validation": self.validation,
            "models": [m.to_dict() for m in self.models],
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "KoopmanBundle":
        if not isinstance(data, dict) or data.get("kind") != "mg_envs.koopman_bundle":
            raise ModelFormatError(f"{source}: not a Koopman model bundle (expected kind 'mg_envs.koopman_bundle')")
        if data.get("format_version") != BUNDLE_FORMAT_VERSION:
            raise ModelFormatError(
                f"{source}: format_version {data.get('format_version')!r}; this mg-envs reads {BUNDLE_FORMAT_VERSION}. "
                "Regenerate it with: python -m baselines.koopman"
            )
        for key in ("preset", "physics", "observables", "control_period_s", "models"):
            if key not in data:
                raise ModelFormatError(f"{source}: missing field {key!r}")
        models = []
        for i, m in enumerate(data["models"]):
            try:
                models.append(EDMDc.from_dict(m))
            except ModelFormatError as exc:
                raise ModelFormatError(f"{source}: models[{i}] (inverter_{i + 1}): {exc}") from None
        if not models:
            raise ModelFormatError(f"{source}: 'models' is empty; expected one model per inverter")
        return cls(models, str(data["preset"]), str(data["physics"]), str(data["observables"]),
                   float(data["control_period_s"]), float(data.get("excitation_v", 1.0)),
                   int(data.get("seed", 0)), int(data.get("n_windows", 0)), dict(data.get("validation", {})))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path


def bundle_filename(preset: str, observables: str) -> str:
    return f"koopman_{preset}_{observables.replace('+', '_')}.json"


def load_bundle(preset_or_path: str = "paper", observables: str = "paper+const") -> KoopmanBundle:
    """A shipped bundle by preset name (``paper``/``stressed``) or any bundle file by path."""
    text = str(preset_or_path)
    if text.endswith(".json") or Path(text).is_file():
        path = Path(text)
        if not path.is_file():
            raise FileNotFoundError(f"Koopman model file {path} does not exist")
        source = str(path)
        raw = path.read_text()
    else:
        if observables not in OBSERVABLE_SETS:
            raise ValueError(f"observables={observables!r}{did_you_mean(observables, OBSERVABLE_SETS)}; "
                             f"shipped sets are {OBSERVABLE_SETS}")
        res = resources.files("baselines") / "data" / bundle_filename(text, observables)
        if not res.is_file():
            raise FileNotFoundError(
                f"no shipped Koopman models for preset {text!r} ({bundle_filename(text, observables)}); "
                f"shipped presets are {sorted(EXCITATION_V)}. Fit them with: python -m baselines.koopman --preset {text}"
            )
        source = bundle_filename(text, observables)
        raw = res.read_text()
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ModelFormatError(f"{source}: not valid JSON ({exc})") from None
    return KoopmanBundle.from_dict(data, source)


def fit_models(data: IdentificationData, observables: str = "paper+const", ridge: float = 0.0) -> list[EDMDc]:
    """One :class:`EDMDc` per inverter on the windows of ``data``."""
    models = []
    for i in range(data.v.shape[2]):
        xs, us = data.local(i)
        X, U, Y = snapshot_pairs(xs, us)
        models.append(EDMDc(observables, ridge=ridge).fit(X, U, Y))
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
             data: IdentificationData | None = None) -> KoopmanBundle:
    """Collect (or take) identification data, resample, split, fit and validate: one bundle."""
    amp = EXCITATION_V.get(preset, 1.0) if excitation_v is None else excitation_v
    if data is None:
        data = collect_identification_data(preset, physics, seed=seed, n_windows=n_windows,
                                           amplitude_v=amp, progress=progress)
    from mg_envs.scenarios import load_scenario

    excitation = load_scenario("identification").excitation
    fit_set, val_set = data.resample(control_period_s).split(excitation.validation_fraction)
    models = fit_models(fit_set, observables)
    report = validation_report(models, val_set)
    return KoopmanBundle(models, preset, physics, observables, control_period_s, amp, seed,
                         data.n_windows, report)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m baselines.koopman",
                                     description="Fit the per-inverter Koopman models and write the shipped bundle files.")
    parser.add_argument("--preset", action="append", choices=sorted(EXCITATION_V), help="preset(s) to fit (default: all)")
    parser.add_argument("--observables", action="append", choices=OBSERVABLE_SETS, help="observable set(s) (default: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(str(resources.files("baselines") / "data")))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for preset in args.preset or sorted(EXCITATION_V):
        data = collect_identification_data(preset, seed=args.seed, amplitude_v=EXCITATION_V[preset], progress=True)
        for obs in args.observables or OBSERVABLE_SETS:
            bundle = identify(preset, obs, seed=args.seed, data=data)
            path = bundle.save(args.out / bundle_filename(preset, obs))
            radii = [inv["spectral_radius"] for inv in bundle.validation["inverters"]]
            err = [inv["multi_step_mean_rel_pct"][-1] for inv in bundle.validation["inverters"]]
            print(f"{path}: spectral radii {np.round(radii, 4).tolist()}, mean error after 0.5 s "
                  f"{np.round(err, 3).tolist()} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
