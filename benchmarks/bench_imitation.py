#!/usr/bin/env python
"""Sample efficiency of PPO with and without the DMPC pretraining (behaviour cloning + DAgger).

Run from the repository root::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_imitation.py --out benchmarks/results_imitation.json
    PYTHONPATH=. python benchmarks/bench_imitation.py --quick --out /tmp/results_imitation.json   # a smoke test
    PYTHONPATH=. python benchmarks/bench_imitation.py --docs-from benchmarks/results_imitation.json

Each run is ``python -m agents.train`` (its :func:`~agents.train.train`, the lean PPO loop) on the
randomized training split of the paper grid with the default settings, for ``--seeds`` seeds
with and without ``--pretrain dmpc`` (the default pretraining: cloning on 61,440 DMPC-driven
agent-steps, two DAgger rounds of 40,960, the critic's warm-up, log-std -3 from then on), each
for ``--timesteps`` agent-steps in all: the pretraining's env steps count. ``--eval-every``
agent-steps (and after each pretraining phase) the deterministic actor runs the same 32
episodes of ``random_test`` (seeds 0-31); the figure is its mean return per inverter (the
training reward, higher is better). For each budget the script gives the mean over seeds with
the half-width of its 95 % confidence interval (Student's t), the agent-steps each arm needs to
reach the batched Koopman-DMPC's own return on those episodes and a tenth of it, and the
wall time of the pretraining. It writes ``results_imitation.json``, the figure
``docs/figures/imitation_sample_efficiency.png`` and (through ``update_docs.py``) the
``imitation`` block of docs/agents.md. Benchmarks print numbers; they never assert.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from agents.train import TrainArgs  # noqa: E402

FIGURE = ROOT / "docs" / "figures" / "imitation_sample_efficiency.png"
EVAL_EPISODES = 32
ARMS = ("scratch", "pretrained")


def log(msg: str) -> None:
    print(f"[bench_imitation {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def ci95(values) -> dict:
    from scipy import stats

    v = np.asarray(values, dtype=float)
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")
    return {"mean": float(v.mean()), "ci95": half, "n": int(len(v))}


def reference_returns(args: TrainArgs) -> dict:
    """The batched DMPC's and the zero action's mean return on the evaluation episodes."""
    from agents.evaluation import EvalSpec
    from agents.imitation import DmpcExpert

    spec = EvalSpec("random_test", args.eval_episodes, preset=args.preset_name, reward_weights={"r": args.r_weight})
    env = spec.env
    env.reset_seeded(spec.seeds)
    expert = DmpcExpert(env, preset=args.preset_name)
    expert.start()
    dmpc = spec(expert.label)  # one episode per grid, every grid from its start: no row resets needed
    zero = spec(lambda obs: np.zeros(len(obs), np.float32))
    return {"koopman_dmpc_batched": float(dmpc["returns"].mean()), "zero_action": float(zero["returns"].mean())}


def run(args: TrainArgs, workdir: Path) -> dict:
    from agents.train import train

    t0 = time.perf_counter()
    out = train(replace(args, out=str(workdir / f"{args.pretrain}_{args.seed}.zip")), progress=False)
    wall = time.perf_counter() - t0
    summary = json.loads(out.with_suffix(".train.json").read_text())
    row = {"seed": args.seed, "wall_s": wall, "agent_steps": summary["agent_steps"],
           "training_agent_steps_per_s": summary["agent_steps_per_s"], "evaluation_s": summary["evaluation_s"],
           "curve": [[c[0], c[1], c[2], c[3]] for c in summary["evaluation"]["curve"]], "load_after": load()}
    if "pretrain" in summary:
        p = summary["pretrain"]
        row["pretrain"] = {"agent_steps": p["agent_steps"], "seconds": p["seconds"], "dataset": p["dataset"],
                           "dmpc_failures": p["dmpc_failures"], "phases": p["phases"]}
    return row


def first_reaching(curve, threshold: float) -> int | None:
    """Agent-steps of the first evaluation at or above ``threshold`` (None: never)."""
    return next((c[0] for c in curve if c[1] >= threshold), None)


def summarise(runs: dict[str, list[dict]], every: int, reference: dict) -> dict:
    budgets = sorted({c[0] for rows in runs.values() for r in rows for c in r["curve"] if c[0] % every == 0})
    table = []
    for b in budgets:
        row = {"agent_steps": b}
        for arm, rows in runs.items():
            vals = [next((c[1] for c in r["curve"] if c[0] == b), None) for r in rows]
            row[arm] = ci95([v for v in vals if v is not None]) if all(v is not None for v in vals) else None
        table.append(row)
    dmpc = reference["koopman_dmpc_batched"]
    thresholds = {"the DMPC's return": dmpc, "a tenth of the DMPC's cost": dmpc / 10}
    reach = {}
    for label, thr in thresholds.items():
        reach[label] = {"threshold": thr}
        for arm, rows in runs.items():
            steps = [first_reaching(r["curve"], thr) for r in rows]
            reach[label][arm] = {"per_seed": steps, "reached": sum(s is not None for s in steps),
                                 **(ci95([s for s in steps if s is not None]) if any(s is not None for s in steps)
                                    else {"mean": None, "ci95": None, "n": 0})}
    return {"budgets": table, "steps_to_reach": reach}


def figure(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    colours = {"scratch": "tab:blue", "pretrained": "tab:red"}
    labels = {"scratch": "PPO from a random actor", "pretrained": "PPO after BC + DAgger of the DMPC"}
    for arm in ARMS:
        pts = [(row["agent_steps"], row[arm]) for row in result["summary"]["budgets"] if row.get(arm)]
        x = np.array([p[0] for p in pts])
        cost = np.array([-p[1]["mean"] for p in pts])
        half = np.array([p[1]["ci95"] for p in pts])
        ax.plot(x, cost, "-o", ms=3, color=colours[arm], label=labels[arm])
        ax.fill_between(x, np.maximum(cost - half, 1e-4), cost + half, color=colours[arm], alpha=0.2, lw=0)
        for r in result["runs"][arm]:
            ax.plot([c[0] for c in r["curve"]], [-c[1] for c in r["curve"]], color=colours[arm], alpha=0.25, lw=0.7)
    ref = result["reference"]
    ax.axhline(-ref["koopman_dmpc_batched"], color="k", ls="--", lw=1, label="batched Koopman-DMPC itself")
    ax.axhline(-ref["zero_action"], color="gray", ls=":", lw=1, label="zero action (droop only)")
    ax.set_yscale("log")
    ax.set_xlabel("agent-steps (the pretraining's env steps included)")
    ax.set_ylabel("cost on random_test (−return, training reward)")
    n = len(result["runs"]["scratch"])
    ax.set_title(f"Sample efficiency on the paper grid, {n} seeds, mean and 95 % band", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ret(x: dict | None) -> str:
    if not x:
        return "-"
    return f"{x['mean']:.3g} ± {x['ci95']:.2g}" if not math.isnan(x["ci95"]) else f"{x['mean']:.3g}"


def markdown(r: dict) -> list[str]:
    """The ``imitation`` block of docs/agents.md from this script's JSON."""
    s, ref, a = r["summary"], r["reference"], r["settings"]
    n = len(r["runs"]["scratch"])
    pre = [x["pretrain"] for x in r["runs"]["pretrained"]]
    lines = [f"From `benchmarks/results_imitation.json` (`benchmarks/bench_imitation.py`, {r['generated']}; "
             f"{r['nproc']} cores, load average {r['load_average_start'][0]:g} at the start and "
             f"{r['load_average_end'][0]:g} at the end; {r['wall_s'] / 60:.0f} min in all).", ""]
    if r.get("quick"):
        lines += ["> **Quick run**: tiny budgets and two seeds, a check that the benchmark runs, not a measurement.", ""]
    lines += [f"PPO (`python -m agents.train`, lean loop, {a['n_grids']} grids, rollouts of {a['n_steps']} steps, "
              f"{a['n_epochs']} epochs) on `random_train`, {n} seeds per arm, {a['timesteps']:,} agent-steps per run "
              f"with the pretraining's; every {a['eval_every']:,} agent-steps the deterministic actor's mean return "
              f"per inverter (training reward; higher is better) on the same {a['eval_episodes']} episodes of "
              "`random_test`, mean ± half-width of the 95 % confidence interval over the seeds. On those episodes "
              f"the batched Koopman-DMPC itself returns {ref['koopman_dmpc_batched']:.3g} and the zero action "
              f"{ref['zero_action']:.3g}. The pretraining (`--pretrain dmpc` with its defaults) took "
              f"{pre[0]['agent_steps']:,} agent-steps ({pre[0]['dataset']:,} labelled states) and "
              f"{np.mean([p['seconds'] for p in pre]):.0f} s per run, DMPC solves and fits included; the DMPC "
              f"failed {sum(p['dmpc_failures'] for p in pre)} solves in all.", "",
              "| agent-steps | PPO from a random actor | PPO after BC + DAgger |", "|---|---|---|"]
    for row in s["budgets"]:
        lines.append(f"| {row['agent_steps']:,} | {_ret(row.get('scratch'))} | {_ret(row.get('pretrained'))} |")
    phases = {}
    for x in r["runs"]["pretrained"]:
        for c in x["curve"]:
            if c[3] in ("bc", "dagger1", "dagger2", "dagger3"):
                phases.setdefault(c[3], []).append((c[0], c[1]))
    if phases:
        lines += ["", "After each pretraining phase (before any PPO update): " + "; ".join(
            f"{name} ({v[0][0]:,} agent-steps) {_ret(ci95([y for _, y in v]))}" for name, v in phases.items()) + "."]
    lines += ["", "Agent-steps until the return first reaches a threshold (mean ± 95 % CI over the seeds that "
              "reached it, and how many did):", "", "| threshold | PPO from a random actor | PPO after BC + DAgger |",
              "|---|---|---|"]
    for label, row in s["steps_to_reach"].items():
        cells = []
        for arm in ARMS:
            x = row[arm]
            cells.append("never" if not x["reached"] else
                         f"{x['mean']:,.0f}" + (f" ± {x['ci95']:,.0f}" if x["n"] > 1 else "") + f" ({x['reached']}/{n})")
        lines.append(f"| {label} ({row['threshold']:.3g}) | {cells[0]} | {cells[1]} |")
    lines += ["", "![Sample efficiency with and without the DMPC pretraining](figures/imitation_sample_efficiency.png)"]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two seeds, tiny budgets: a smoke test")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per arm (default 5)")
    parser.add_argument("--timesteps", type=int, default=1_024_000, help="agent-steps per run, pretraining included")
    parser.add_argument("--eval-every", type=int, default=102_400, help="agent-steps between evaluations")
    parser.add_argument("--out", help="also write the JSON to this file")
    parser.add_argument("--figure", default=str(FIGURE), help="the figure's path ('' for none)")
    parser.add_argument("--no-docs", action="store_true", help="do not rewrite docs/agents.md's block")
    parser.add_argument("--docs-from", help="run nothing: the figure and the docs block from this results file")
    ns = parser.parse_args(argv)
    if ns.docs_from:
        result = json.loads(Path(ns.docs_from).read_text())
        if ns.figure:
            figure(result, Path(ns.figure))
        from benchmarks import update_docs

        return update_docs.main(["--only", "imitation"])
    for name in ("seeds", "timesteps", "eval_every"):
        if getattr(ns, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(ns, name)}: expected at least 1")
    base = TrainArgs(eval_every=ns.eval_every, eval_episodes=EVAL_EPISODES, timesteps=ns.timesteps)
    if ns.quick:
        ns.seeds = min(ns.seeds, 2)
        base = replace(base, n_grids=8, n_steps=32, batch_size=640, timesteps=12_800, eval_every=2_560,
                       eval_episodes=4, bc_steps=2_560, dagger_steps=1_280, bc_epochs=5, critic_epochs=2)
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    result = {"quick": ns.quick, "load_average_start": load(), "nproc": os.cpu_count(), "torch": torch.__version__,
              "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "settings": {k: v for k, v in asdict(base).items() if k not in ("out", "seed", "pretrain")}}
    result["reference"] = reference_returns(base)
    log(f"references on random_test: {result['reference']} (load {load()[0]})")
    runs: dict[str, list[dict]] = {arm: [] for arm in ARMS}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(ns.seeds):
            for arm in ARMS:
                args = replace(base, seed=seed, pretrain="dmpc" if arm == "pretrained" else "none")
                runs[arm].append(run(args, Path(tmp)))
                c = runs[arm][-1]["curve"]
                log(f"seed {seed} {arm}: return {c[0][1]:.3g} at {c[0][0]} -> {c[-1][1]:.3g} at {c[-1][0]:,} "
                    f"({runs[arm][-1]['wall_s']:.0f} s, load {load()[0]})")
    result["runs"] = runs
    result["summary"] = summarise(runs, base.eval_every, result["reference"])
    result["load_average_end"] = load()
    result["wall_s"] = time.perf_counter() - t0
    text = json.dumps(result, indent=1)
    print(text)
    if ns.out:
        Path(ns.out).write_text(text + "\n")
    if ns.figure:
        figure(result, Path(ns.figure))
    if not ns.no_docs and ns.out and Path(ns.out).resolve() == (ROOT / "benchmarks" / "results_imitation.json").resolve():
        from benchmarks import update_docs

        update_docs.main(["--only", "imitation"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
