#!/usr/bin/env python
"""Soak test: a long run of the vector env with random events, faults and resets.

Run from the repository root::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_soak.py --out benchmarks/results_soak.json
    python benchmarks/bench_soak.py --quick --out /tmp/results_soak.json      # about a minute
    python benchmarks/bench_soak.py --docs-from benchmarks/results_soak.json   # docs/performance.md block

Two natively batched vector envs run side by side, stepped in turn with seeded random actions
in [-1.2, 1.2] (so some are clipped):

- ``random_train``: random load levels, random events (load steps, line switching, graph
  changes), random communication graphs; every row autoresets when its episode ends;
- ``faults/random_train``: the same plus random faults (packet drop, communication delay,
  measurement noise and delay, link losses, inverter trips and reconnections).

Every ``--reset-every`` vector steps both envs are also reset explicitly with fresh seeds (all
rows at once), on top of the per-row autoresets.

What is counted. An *env-step* is one row advancing one control step (a vector step of R rows
is R env-steps); an *agent-step* is one inverter of one row advancing one step (env-steps x the
number of inverters). The run length ``--env-steps`` counts env-steps over both envs.

What is sampled, every ``--samples`` th of the run: the resident set size (``/proc/self/statm``)
and Python's traced allocations (``tracemalloc``: current and peak; tracing slows Python-level
allocation, so the throughput is measured with it on and reported as such; ``--no-tracemalloc``
turns it off). The growth is the slope of a least-squares line through the samples of the
second half of the run, in MB per million env-steps (the first half includes the warm-up, while
the env's network caches fill to their 512 entries).

Repeatability: every step's observations, rewards and termination flags go into one SHA-256
hash. The first ``--check-steps`` vector steps are run again in a fresh subprocess with another
``PYTHONHASHSEED``; its hash at that point must equal the main run's (``"repeatable"``).

One JSON object goes to stdout (and to ``--out``); progress goes to stderr. Benchmarks print
numbers, they never assert.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from mg_envs.envs.vector_env import MicrogridVectorEnv  # noqa: E402

SCENARIOS = ("random_train", "faults/random_train")
DOC = ROOT / "docs" / "performance.md"
FIGURE = ROOT / "docs" / "figures" / "soak_memory.png"
BLOCK = "soak"


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def rss_mb() -> float:
    """Resident set size of this process (MB)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # not Linux: the peak, from getrusage (kB on Linux, bytes on macOS)
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / (2**20 if sys.platform == "darwin" else 2**10)


class Soak:
    """The two vector envs, their seeded action and reset streams, and the running hash."""

    def __init__(self, rows: int, seed: int):
        self.envs = [MicrogridVectorEnv(rows, scenario=name) for name in SCENARIOS]
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.hash = hashlib.sha256()
        self.counts: collections.Counter = collections.Counter()
        self.reasons: collections.Counter = collections.Counter()
        self.n_inv = self.envs[0].core.n_inv
        self.rows = rows
        self.reset(0)

    def reset(self, k: int) -> None:
        for e, env in enumerate(self.envs):
            obs, _ = env.reset(seed=int(self.seed * 1_000_003 + 7919 * k + 104_729 * e) % 2**31)
            self.hash.update(obs.tobytes())
        self.counts["explicit_resets"] += 1

    def step(self) -> None:
        for env in self.envs:
            actions = self.rng.uniform(-1.2, 1.2, (self.rows, self.n_inv)).astype(np.float32)
            was_done = env.core.needs_reset.copy()
            obs, reward, term, trunc, info = env.step(actions)
            h = self.hash
            h.update(obs.tobytes())
            h.update(reward.tobytes())
            h.update(term.tobytes())
            h.update(trunc.tobytes())
            c = self.counts
            c["env_steps"] += self.rows
            c["autoresets"] += int(was_done.sum())
            c["terminated"] += int(term.sum())
            c["truncated"] += int(trunc.sum())
            c["clipped_actions"] += int(info["clipped"].sum())
            if info["event_fired"].any():
                for labels in env.last_events():
                    for label in labels:
                        c["events"] += 1
                        c["event:" + label.split(" ")[0]] += 1
            if term.any():
                for reason in env.failure_reason():
                    if reason is not None:
                        self.reasons[reason.split(":")[0]] += 1
            if not np.isfinite(obs).all():
                c["non_finite_observations"] += 1
            if not all(np.isfinite(info[k]).all() for k in ("v", "p", "q", "omega", "u")):
                c["non_finite_infos"] += 1


def run_prefix(rows: int, seed: int, vector_steps: int, reset_every: int) -> str:
    """The hash after the first ``vector_steps`` steps of a fresh run (the repeatability check)."""
    soak = Soak(rows, seed)
    for k in range(1, vector_steps + 1):
        soak.step()
        if k % reset_every == 0:
            soak.reset(k // reset_every)
    return soak.hash.hexdigest()


def slope_mb_per_million(steps: np.ndarray, mb: np.ndarray) -> float | None:
    keep = steps >= steps[-1] / 2
    if keep.sum() < 3:
        return None
    return float(np.polyfit(steps[keep], mb[keep], 1)[0] * 1e6)


def run(args) -> dict:
    per_vector_step = 2 * args.rows
    vector_steps = max(1, -(-args.env_steps // per_vector_step))
    every = max(1, vector_steps // args.samples)
    check = min(args.check_steps, vector_steps)
    log(f"soak: {vector_steps} vector steps x {per_vector_step} rows = {vector_steps * per_vector_step} env-steps, "
        f"load {os.getloadavg()[0]:.2f}")
    if args.tracemalloc:
        tracemalloc.start()
    soak = Soak(args.rows, args.seed)
    samples = {"env_steps": [], "rss_mb": [], "traced_mb": [], "traced_peak_mb": [], "wall_s": []}
    prefix_hash = None
    t0 = time.perf_counter()
    cpu0 = time.process_time()

    def sample() -> None:
        samples["env_steps"].append(int(soak.counts["env_steps"]))
        samples["rss_mb"].append(round(rss_mb(), 3))
        cur, peak = tracemalloc.get_traced_memory() if args.tracemalloc else (0, 0)
        samples["traced_mb"].append(round(cur / 2**20, 4))
        samples["traced_peak_mb"].append(round(peak / 2**20, 4))
        samples["wall_s"].append(round(time.perf_counter() - t0, 3))

    sample()
    for k in range(1, vector_steps + 1):
        soak.step()
        if k % args.reset_every == 0:
            soak.reset(k // args.reset_every)
        if k == check:
            prefix_hash = soak.hash.hexdigest()
        if k % every == 0 or k == vector_steps:
            sample()
            if k % (every * 10) == 0:
                log(f"  {soak.counts['env_steps']:>10} env-steps  rss {samples['rss_mb'][-1]:.1f} MB  "
                    f"traced {samples['traced_mb'][-1]:.2f} MB")
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    if args.tracemalloc:
        tracemalloc.stop()
    log(f"  repeatability: the first {check} vector steps again in a fresh process")
    env = dict(os.environ, PYTHONHASHSEED="12345", OPENBLAS_NUM_THREADS="1")
    out = subprocess.run([sys.executable, __file__, "--prefix-only", str(check), "--rows", str(args.rows),
                          "--seed", str(args.seed), "--reset-every", str(args.reset_every)],
                         capture_output=True, text=True, env=env, check=True)
    other = json.loads(out.stdout)["hash"]
    steps = np.array(samples["env_steps"], dtype=float)
    c = soak.counts
    return {
        "benchmark": "bench_soak",
        "quick": args.quick,
        "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                    "cores": os.cpu_count(), "load_average_end": [round(x, 2) for x in os.getloadavg()]},
        "settings": {"scenarios": list(SCENARIOS), "rows_per_env": args.rows, "inverters": soak.n_inv,
                     "seed": args.seed, "reset_every_vector_steps": args.reset_every,
                     "tracemalloc": args.tracemalloc, "actions": "uniform in [-1.2, 1.2], seeded"},
        "counts": {"vector_steps_per_env": vector_steps, "env_steps": int(c["env_steps"]),
                   "agent_steps": int(c["env_steps"]) * soak.n_inv, **{k: int(v) for k, v in sorted(c.items())
                                                                        if k != "env_steps"}},
        "termination_reasons": dict(soak.reasons),
        "time": {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
                 "env_steps_per_s": round(c["env_steps"] / wall), "agent_steps_per_s": round(c["env_steps"] * soak.n_inv / wall)},
        "memory": {"rss_start_mb": samples["rss_mb"][0], "rss_end_mb": samples["rss_mb"][-1],
                   "rss_max_mb": max(samples["rss_mb"]),
                   "rss_growth_mb_per_million_env_steps": slope_mb_per_million(steps, np.array(samples["rss_mb"])),
                   "traced_end_mb": samples["traced_mb"][-1], "traced_peak_mb": max(samples["traced_peak_mb"]),
                   "traced_growth_mb_per_million_env_steps":
                       slope_mb_per_million(steps, np.array(samples["traced_mb"])) if args.tracemalloc else None},
        "repeatability": {"check_vector_steps": check, "hash_main": prefix_hash, "hash_fresh_process": other,
                          "repeatable": prefix_hash == other, "hash_full_run": soak.hash.hexdigest()},
        "samples": samples,
    }


# ------------------------------------------------------------------ docs
def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = res["samples"]
    steps = np.array(s["env_steps"]) / 1e6
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.0), dpi=110)
    panels = [("resident set size (MB)", s["rss_mb"])]
    if res["settings"]["tracemalloc"]:
        panels.append(("traced Python allocations (MB)", s["traced_mb"]))
    for ax, (title, values) in zip(axes, panels):
        ax.plot(steps, values)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("env-steps (millions)")
        ax.set_ylim(0, max(values) * 1.15)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Soak: {res['counts']['env_steps']:,} env-steps with random events, faults and resets", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def doc_lines(res: dict, source: str) -> list[str]:
    c, m, t, r = res["counts"], res["memory"], res["time"], res["repeatability"]

    def growth(x):
        return "n/a" if x is None else f"{x:+.3f}"

    kinds = ", ".join(f"{k.split(':', 1)[1]} {v:,}" for k, v in c.items() if k.startswith("event:"))
    reasons = ", ".join(f"{k} {v:,}" for k, v in res["termination_reasons"].items()) or "none"
    mode = "quick mode" if res["quick"] else "full run"
    return [
        f"Generated from `{source}` ({res['generated']}, {mode}; {res['machine']['cpu']}, "
        f"load average {res['machine']['load_average_end'][0]} at the end).",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| env-steps (rows x control steps, both envs) | {c['env_steps']:,} |",
        f"| agent-steps (env-steps x {res['settings']['inverters']} inverters) | {c['agent_steps']:,} |",
        f"| vector steps per env ({res['settings']['rows_per_env']} rows each) | {c['vector_steps_per_env']:,} |",
        f"| autoresets, explicit resets of all rows | {c.get('autoresets', 0):,}, {c.get('explicit_resets', 0):,} |",
        f"| events fired | {c.get('events', 0):,} ({kinds}) |",
        f"| terminations (reason) | {c.get('terminated', 0):,} ({reasons}) |",
        f"| non-finite observations, non-finite infos | {c.get('non_finite_observations', 0)}, "
        f"{c.get('non_finite_infos', 0)} |",
        f"| wall time, throughput | {t['wall_s']:.1f} s, {t['env_steps_per_s']:,} env-steps/s "
        f"({t['agent_steps_per_s']:,} agent-steps/s, tracemalloc {'on' if res['settings']['tracemalloc'] else 'off'}) |",
        f"| RSS start, end, max | {m['rss_start_mb']:.1f}, {m['rss_end_mb']:.1f}, {m['rss_max_mb']:.1f} MB |",
        f"| RSS growth over the second half | {growth(m['rss_growth_mb_per_million_env_steps'])} MB per million env-steps |",
        f"| traced Python memory at the end, peak | {m['traced_end_mb']:.2f}, {m['traced_peak_mb']:.2f} MB |",
        f"| traced growth over the second half | {growth(m['traced_growth_mb_per_million_env_steps'])} MB per million env-steps |",
        f"| same seed, fresh process: first {r['check_vector_steps']:,} vector steps | "
        f"{'identical' if r['repeatable'] else 'DIFFERENT'} (SHA-256 `{r['hash_main'][:16]}`) |",
        "",
        f"![memory during the soak](figures/{FIGURE.name})",
    ]


def write_docs(res: dict, source: str) -> None:
    figure(res, FIGURE)
    text = DOC.read_text()
    start, end = f"<!-- generated:{BLOCK} -->", "<!-- /generated -->"
    body = "\n".join([start, *doc_lines(res, source), end])
    if start in text:
        head, rest = text.split(start, 1)
        text = head + body + rest.split(end, 1)[1]
    else:
        raise SystemExit(f"{DOC} has no '{start}' block; add the section first")
    DOC.write_text(text)
    log(f"wrote the {BLOCK} block of {DOC} and {FIGURE}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env-steps", type=int, default=2**21, help="env-steps over both envs (default 2 097 152)")
    ap.add_argument("--rows", type=int, default=32, help="rows of each of the two vector envs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reset-every", type=int, default=997, help="explicit reset of every row every k vector steps")
    ap.add_argument("--samples", type=int, default=200, help="memory samples over the run")
    ap.add_argument("--check-steps", type=int, default=2000, help="vector steps rerun in a fresh process")
    ap.add_argument("--no-tracemalloc", dest="tracemalloc", action="store_false")
    ap.add_argument("--quick", action="store_true", help="131 072 env-steps, 400 steps rerun")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--docs-from", type=Path, help="write docs/performance.md's soak block from a results file")
    ap.add_argument("--prefix-only", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.prefix_only is not None:
        print(json.dumps({"hash": run_prefix(args.rows, args.seed, args.prefix_only, args.reset_every)}))
        return 0
    if args.docs_from is not None:
        write_docs(json.loads(args.docs_from.read_text()), args.docs_from.as_posix())
        return 0
    if args.quick:
        args.env_steps, args.check_steps = min(args.env_steps, 2**17), min(args.check_steps, 400)
    res = run(args)
    text = json.dumps(res, indent=1)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
