"""The wall time of each part of the two CI jobs, from a fresh clone, into the README.

Every part of ``.ci/test`` and ``.ci/reproduce`` (each install, the test suite, the reproduction,
its check) appends its wall time and the load average before and after it to ``.ci-times.jsonl``
(``timed`` in ``.ci/lib.sh``). After both jobs ran in a fresh clone::

    git clone . /tmp/mg-clone && (cd /tmp/mg-clone && bash .ci/test && bash .ci/reproduce)
    python benchmarks/ci_times.py --from /tmp/mg-clone/.ci-times.jsonl

writes ``benchmarks/results_ci.json`` (the last record of each part) and the README's block
``<!-- generated:ci-times -->`` from it; ``python benchmarks/ci_times.py --run`` does all three
steps itself (a fresh clone of the committed ``HEAD`` in a temporary folder, both jobs, the
results file; ``benchmarks/run_all.py`` runs it so); ``python benchmarks/ci_times.py`` (no
``--from``) rewrites the block from the results file, ``--check`` only says whether it is current.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results_ci.json"
README = ROOT / "README.md"
KEY = "ci-times"
END = "<!-- /generated -->"


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def collect(jsonl: Path) -> dict:
    """The results of a ``.ci-times.jsonl``: the last record of each part, in the order they ran."""
    records = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    if not records:
        raise SystemExit(f"{jsonl} holds no timed part; run bash .ci/test and bash .ci/reproduce first")
    last = {}
    for rec in records:
        last.pop(rec["part"], None)
        last[rec["part"]] = rec
    parts = list(last.values())
    failed = [p["part"] for p in parts if p.get("exit_status", 0) != 0]
    if failed:
        raise SystemExit(f"{jsonl}: these parts failed, their times mean nothing: {', '.join(failed)}")
    return {"generated": _dt.datetime.now().isoformat(timespec="seconds"), "source": str(jsonl),
            "cpu": _cpu(), "n_cpus": parts[0].get("n_cpus"), "parts": parts}


def run_jobs() -> dict:
    """Both CI jobs in a fresh clone of the committed ``HEAD``; their results (see :func:`collect`)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MG_ENVS_", "VIRTUAL_ENV"))}
    with tempfile.TemporaryDirectory(prefix="mg-envs-ci-") as tmp:
        clone = Path(tmp) / "clone"
        subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
        for job in (".ci/test", ".ci/reproduce"):
            print(f"ci_times: bash {job} in a fresh clone ({clone})", file=sys.stderr, flush=True)
            done = subprocess.run(["bash", job], cwd=clone, env=env)
            if done.returncode != 0:
                raise SystemExit(f"bash {job} failed in the fresh clone {clone} (exit {done.returncode}); "
                                 "its times mean nothing")
        return collect(clone / ".ci-times.jsonl")


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def block(results: dict | None) -> list[str]:
    """The README block's lines (between its markers); without results, what to run to get them."""
    if results is None:
        return ["Not measured yet: `benchmarks/results_ci.json` does not exist. Run both jobs in a fresh clone and "
                "`python benchmarks/ci_times.py --from <clone>/.ci-times.jsonl` (see that script) to fill this table."]
    lines = [f"Measured in a fresh clone on {results['generated'][:10]} ({results['cpu']}, {results['n_cpus']} CPUs), "
             "written by `benchmarks/ci_times.py` from the times the jobs record (`.ci-times.jsonl`). "
             "The load average is the machine's before and after each part (1-minute value; above the "
             "number of CPUs, other work shared the machine and the times are longer than on a quiet one).", "",
             "| job: part | wall time | load average before / after |", "|---|---|---|"]
    totals: dict[str, float] = {}
    for p in results["parts"]:
        job = p["part"].split(":", 1)[0]
        totals[job] = totals.get(job, 0.0) + p["wall_s"]
        lines.append(f"| {p['part']} | {_minutes(p['wall_s'])} | {p['load_before'][0]:.1f} / {p['load_after'][0]:.1f} |")
    lines += [f"| **{job}, total** | **{_minutes(t)}** | |" for job, t in totals.items()]
    return lines


def replace_block(text: str, lines: list[str]) -> str:
    start = f"<!-- generated:{KEY} -->"
    if start not in text:
        raise SystemExit(f"README.md has no {start} ... {END} block")
    head, rest = text.split(start, 1)
    if END not in rest:
        raise SystemExit(f"README.md's {start} block has no {END}")
    return head + start + "\n" + "\n".join(lines) + "\n" + END + rest.split(END, 1)[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/ci_times.py", description=__doc__.splitlines()[0])
    parser.add_argument("--from", dest="source", type=Path, default=None,
                        help="a .ci-times.jsonl to read (else the README block is rewritten from results_ci.json)")
    parser.add_argument("--run", action="store_true",
                        help="run both jobs in a fresh clone of HEAD first and write results_ci.json from them")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"the results file (default {RESULTS.name})")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if README.md is not current")
    args = parser.parse_args(argv)
    out = args.out if args.out.is_absolute() else ROOT / args.out
    if args.check and (args.source is not None or args.run):
        parser.error("--check compares README.md with results_ci.json; it takes no --from or --run")
    if args.source is not None and args.run:
        parser.error("give --from FILE or --run, not both")
    if args.source is not None or args.run:
        results = run_jobs() if args.run else collect(args.source)
        out.write_text(json.dumps(results, indent=1) + "\n")
    results = json.loads(out.read_text()) if out.is_file() else None
    text = README.read_text()
    new = replace_block(text, block(results))
    if args.check:
        if new != text:
            print("README.md's ci-times block is not what benchmarks/results_ci.json gives; run "
                  "python benchmarks/ci_times.py", file=sys.stderr)
            return 1
        return 0
    README.write_text(new)
    print(f"README.md: ci-times block from {out.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
