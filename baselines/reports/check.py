"""Does a reproduction give the committed numbers? Compare two ``results.json`` of ``mg-eval reproduce``.

    python -m baselines.reports.check results/results.json docs/results/results.json
    python -m baselines.reports.check --write-quick      # rewrite tests/data/reproduce_quick_results.json

The main job (``bash .ci/reproduce``) ends with the first command: it exits 1 and lists every
number that differs when the fresh run does not reproduce the committed report. The test suite
runs the quick mode (``mg-eval reproduce --quick``, the same code path on less data) and
compares it with ``tests/data/reproduce_quick_results.json``, which ``--write-quick`` writes.

What is compared, and how closely (:func:`compare_results`):

* **timings are not compared**: ``timings_s`` and every measured time (keys with ``_us_``,
  ``cycle_``, ``solver_median``/``solver_p99``, ``fleet_act``; the speed ``ratios`` of (h)) depend
  on the machine and its load;
* **file links** (``signals``, ``figure``) are compared by file name: the folder depends on
  ``--out`` and ``--report``;
* **everything else exactly, up to float rounding**: every other number is computed from seeded
  data by deterministic code (identification, least squares, OSQP, CasADi and SLSQP solves with
  iteration limits and no time limits, the numpy PPO actor), so the same image on the same CPU
  gives the same bits (two runs here: identical). Another CPU or BLAS build rounds differently:
  against the committed run of docs/results (made earlier on another machine or with other BLAS
  threads), 16,615 of 17,760 numbers differed in
  their last bits, by at most 2.6e-9 (relative) for every controller but PPO and 5.9e-7 for
  PPO, whose actor computes in float32 (epsilon 1.2e-7) inside a closed loop. Numbers are held
  to ``REL_TOL`` = 1e-5 (``ABS_TOL`` = 1e-9 near zero), a margin of 17 over that, while any
  change of method, data, settings or a policy's output moves them by far more. A spread over
  seeds (``*_ci95``), the difference of nearly equal costs, is held to 1e-5 of its mean (the
  key without ``_ci95``) instead. Strings, booleans, integers, nulls and the structure (keys,
  list lengths, which policies ran or were skipped) must be equal.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tempfile
from pathlib import Path

#: Relative and absolute tolerance on every compared float (see the module docstring).
REL_TOL, ABS_TOL = 1e-5, 1e-9
#: Keys whose whole subtree is measured time.
TIMING_SUBTREES = ("timings_s", "ratios")
#: Leaf keys that are measured times.
TIMING_KEY = re.compile(r"(_us_|^cycle_|^solver_(median|p99)|^fleet_act)")
#: Leaf keys that are links to files written by the run.
FILE_KEYS = ("signals", "figure")
QUICK_FILE = Path(__file__).resolve().parents[2] / "tests" / "data" / "reproduce_quick_results.json"


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def compare_results(new, committed, *, rel_tol: float = REL_TOL, abs_tol: float = ABS_TOL) -> list[str]:
    """Every difference between two results structures, as ``path: new vs committed`` lines
    (empty when they agree; the rules are in the module docstring)."""
    out: list[str] = []

    def walk(a, b, path: str, key: str, scale: float = 0.0, files: bool = False) -> None:
        if key in TIMING_SUBTREES or (key and TIMING_KEY.search(key)):
            return
        files = files or key in FILE_KEYS  # links, or a dict / list of links
        if files and isinstance(a, str) and isinstance(b, str):
            if Path(a).name != Path(b).name:
                out.append(f"{path}: file {Path(a).name!r} vs {Path(b).name!r}")
            return
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b), key=str):
                where = f"{path}.{k}" if path else str(k)
                if k not in a:
                    out.append(f"{where}: missing in the new results")
                elif k not in b:
                    out.append(f"{where}: not in the committed results")
                else:
                    mean = b.get(str(k)[:-5]) if str(k).endswith("_ci95") else None
                    walk(a[k], b[k], where, str(k), abs(mean) * rel_tol if _is_number(mean) else 0.0, files)
            return
        if isinstance(a, list) and isinstance(b, list):
            if len(a) != len(b):
                out.append(f"{path}: {len(a)} entries vs {len(b)}")
                return
            for i, (x, y) in enumerate(zip(a, b)):
                walk(x, y, f"{path}[{i}]", key, files=files)
            return
        if _is_number(a) and _is_number(b):
            if isinstance(a, int) and isinstance(b, int):
                if a != b:
                    out.append(f"{path}: {a} vs {b}")
            elif not math.isclose(float(a), float(b), rel_tol=rel_tol, abs_tol=max(abs_tol, scale)):
                out.append(f"{path}: {a!r} vs {b!r} (relative difference "
                           f"{abs(a - b) / max(abs(a), abs(b)):.3g})")
            return
        if a != b or type(a) is not type(b):
            out.append(f"{path}: {a!r} vs {b!r}")

    walk(new, committed, "", "")
    return out


def _load(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"baselines.reports.check: cannot read {path}: {exc}") from None


def write_quick(path: Path = QUICK_FILE) -> Path:
    """Run the quick reproduction (no figures) and write its results.json to ``path``."""
    from baselines.reports.paper import reproduce
    from baselines.reports.settings import ReproduceSettings

    with tempfile.TemporaryDirectory() as tmp:
        reproduce(Path(tmp) / "quick", ReproduceSettings.make(quick=True), progress=True, plots=False,
                  log=lambda msg: print(msg, file=sys.stderr))
        path.write_text((Path(tmp) / "quick" / "results.json").read_text())
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m baselines.reports.check", description=__doc__.splitlines()[0])
    parser.add_argument("new", nargs="?", type=Path, help="results.json of the run to check")
    parser.add_argument("committed", nargs="?", type=Path, help="results.json it must reproduce")
    parser.add_argument("--write-quick", action="store_true",
                        help=f"run mg-eval reproduce --quick and write its results.json to {QUICK_FILE}")
    args = parser.parse_args(argv)
    if args.write_quick:
        print(write_quick())
        return 0
    if args.new is None or args.committed is None:
        parser.error("give the new and the committed results.json (or --write-quick)")
    diffs = compare_results(_load(args.new), _load(args.committed))
    if diffs:
        print(f"{args.new} does not reproduce {args.committed}: {len(diffs)} difference(s) (timings not compared, "
              f"numbers to a relative {REL_TOL:g}):", file=sys.stderr)
        for line in diffs[:200]:
            print(f"  {line}", file=sys.stderr)
        if len(diffs) > 200:
            print(f"  ... and {len(diffs) - 200} more", file=sys.stderr)
        return 1
    print(f"{args.new} reproduces {args.committed} (timings not compared, numbers to a relative {REL_TOL:g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
