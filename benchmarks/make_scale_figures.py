"""The cost-against-size figure of docs/performance.md, drawn from the benchmark JSON files.

Reads ``benchmarks/results_scale_controllers.json`` (``bench_scale_controllers.py``) and the env's
size sweep (``"by_size"``, at the top of ``benchmarks/results_scale.json`` from ``bench_scale.py``
or under ``"scale"`` in ``benchmarks/results_envs.json``) when there is one; writes
``docs/figures/scale_cost.png``:

* left: cost per agent-step (us, log-log) against the number of inverters: every controller's
  ``act`` for the whole fleet divided by N, and the env's step per agent (PettingZoo and the
  vector env), all on one core;
* right: time from measurement to input per control step: each distributed controller alone
  (per inverter, as on its own processor) against the centralised MPC's one solve, with the
  control period T_s = 100 ms for scale.

It also rewrites the table between ``<!-- generated:scale-controllers -->`` and
``<!-- /generated -->`` in docs/performance.md from the same JSON. Run from the repository root::

    PYTHONPATH=. python benchmarks/make_scale_figures.py
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LABELS = {"koopman-dmpc": "Koopman-DMPC", "central-mpc": "centralised MPC", "consensus": "consensus",
          "droop": "droop"}
STYLE = {"koopman-dmpc": ("C0", "o"), "central-mpc": ("C3", "s"), "consensus": ("C2", "^"), "droop": ("C7", "v")}


def _env_curves(path: Path) -> dict[str, tuple[list[int], list[float]]]:
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    scale = data.get("scale", data)
    by_size = scale.get("by_size") if isinstance(scale, dict) else None
    if not by_size:
        return {}
    curves = {"env: PettingZoo step / N": ([], []), "env: vector env per agent-step": ([], [])}
    for n, row in sorted(by_size.items(), key=lambda kv: int(kv[0])):
        pz, vec = row.get("pettingzoo_auto", {}), row.get("vector_auto", {})
        if "per_agent_us" in pz:
            curves["env: PettingZoo step / N"][0].append(int(n))
            curves["env: PettingZoo step / N"][1].append(pz["per_agent_us"])
        if "per_agent_step_us" in vec:
            curves["env: vector env per agent-step"][0].append(int(n))
            curves["env: vector env per agent-step"][1].append(vec["per_agent_step_us"])
    return {k: v for k, v in curves.items() if v[0]}


def make_figure(controllers_json: Path, envs_json: Path, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doc = json.loads(controllers_json.read_text())
    rows = doc["results"]
    fig, (ax_c, ax_l) = plt.subplots(1, 2, figsize=(11, 4.4))
    for name in LABELS:
        pts = [(r["n_inverters"], r["controllers"][name]) for r in rows if name in r["controllers"]]
        if not pts:
            continue
        colour, marker = STYLE[name]
        ns = [n for n, _ in pts]
        ax_c.loglog(ns, [c["per_agent_step_us"]["median"] for _, c in pts], marker=marker, color=colour,
                    label=LABELS[name])
        ax_l.loglog(ns, [c["latency_us"]["median"] for _, c in pts], marker=marker, color=colour,
                    label=LABELS[name] + (" (one solve)" if name == "central-mpc" else " (per inverter)"))
    for k, (label, (ns, us)) in enumerate(_env_curves(envs_json).items()):
        ax_c.loglog(ns, us, ls="--", color=f"C{4 + k}", marker=".", label=label)
    ax_l.axhline(1e5, color="k", ls=":", lw=1, label="T_s = 100 ms")
    ax_c.set(xlabel="inverters N", ylabel="us per agent-step (one core)", title="cost per agent-step")
    ax_l.set(xlabel="inverters N", ylabel="us per control step", title="time from measurement to input")
    for ax in (ax_c, ax_l):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    load = doc.get("load_average_end")
    fig.suptitle(f"synthetic {doc['topology']} grids, H_p = {doc['horizon']}, medians over {doc['trials']} "
                 f"interleaved trials" + (f" (load average at the end {load[0]:.1f})" if load else ""), fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


MARK, END = "<!-- generated:scale-controllers -->", "<!-- /generated -->"


def _f(x: float) -> str:
    return f"{x:.3g}" if x < 1e3 else f"{x:,.0f}"


#: The two per-inverter times of the DMPC, in the order the docs give them, with their labels.
PER_INVERTER = (("per_inverter_in_fleet_us", "in the closed loop of the fleet",
                 "all N controllers taking turns on one core inside the simulation, what a simulator user waits on"),
                ("per_inverter_us", "on its own hardware",
                 "one inverter's controller alone on the core, fed its recorded observations, as on its own processor"))


def flatness_lines(doc: dict, bold: bool = True, why: str = "the working-set line below shows why") -> list[str]:
    """The DMPC's per-inverter time at the smallest and largest N, closed loop first, each judged."""
    flat = doc.get("dmpc_flatness") or {}
    out = []
    for key, label, how in PER_INVERTER:
        if key not in flat:
            continue
        f = flat[key]
        verdict = "met" if f["within_target"] else "not met"
        out.append(f"- Koopman-DMPC per inverter and step, **{label}** ({how}): {_f(f['median_small_us'])} µs at "
                   f"N = {flat['n_small']}, {_f(f['median_large_us'])} µs at N = {flat['n_large']}, ratio "
                   f"{f['ratio']:.2f} (largest over smallest median across all N {f['max_over_min']:.2f}); flatness "
                   f"target ratio ≤ {1 + flat['target_frac']:.2f}: " + (f"**{verdict}**" if bold else verdict) + ".")
    both = [flat[k]["within_target"] for k, _, _ in PER_INVERTER if k in flat]
    if len(both) == 2:
        if all(both):
            out.append("- The target is met on both figures.")
        elif not any(both):
            out.append("- The target is met on neither figure.")
        else:
            passes = next(label for (k, label, _), ok in zip(PER_INVERTER, both) if ok)
            fails = next(label for (k, label, _), ok in zip(PER_INVERTER, both) if not ok)
            text = f"- The target is met {passes} and not {fails}"
            if not both[0]:  # alone it is flat, in the fleet it is not
                text += f": the computation per inverter does not grow with N, the time in the fleet does ({why})"
            out.append(text + ".")
    return out


def markdown_table(doc: dict) -> list[str]:
    """The scale section's block: the DMPC's two per-inverter times judged, then the per-size table."""
    names = [n for n in LABELS if any(n in r["controllers"] for r in doc["results"])]
    lines = flatness_lines(doc)
    head = ["N", "identification (s)"]
    for n in names:
        head.append(f"{LABELS[n]}: one solve / per agent-step (µs)" if n == "central-mpc"
                    else f"{LABELS[n]}: per inverter in the fleet / on own hardware / per agent-step (µs)")
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in doc["results"]:
        cells = [str(r["n_inverters"]), f"{r['identification_s']:.2g}"]
        for n in names:
            c = r["controllers"].get(n)
            if c is None:
                cells.append("-")
            elif n == "central-mpc":
                cells.append(f"{_f(c['latency_us']['median'])} / {_f(c['per_agent_step_us']['median'])}")
            else:
                fleet = c.get("per_inverter_in_fleet_us", {}).get("median")
                cells.append(f"{'-' if fleet is None else _f(fleet)} / {_f(c['per_inverter_us']['median'])} / "
                             f"{_f(c['per_agent_step_us']['median'])}")
        lines.append("| " + " | ".join(cells) + " |")
    ws = (doc.get("dmpc_working_set_us") or {}).get("median_us_by_k")
    if ws:
        lines += ["", f"Koopman-DMPC per inverter when k of the N = {doc['dmpc_working_set_us']['n_inverters']} "
                      "controllers take turns on the core (same computation, growing working set): "
                      + ", ".join(f"k = {k}: {_f(us)} µs" for k, us in ws.items()) + "."]
    lines += ["", f"Held to: Koopman-DMPC and the centralised MPC, Koopman-DMPC's default cost and box at "
                  f"H_p = {doc['horizon']} (the centralised MPC the same cost summed over the inverters); consensus "
                  "its gains; droop nothing. The table compares times, not closed-loop costs."]
    load = doc.get("load_average_end")
    lines += ["", f"Run: {doc['trials']} trial(s), at least {doc['min_samples']} inverter-steps per controller, size and "
                  f"trial, {doc['duration_s']:g} s episodes; load average at the end {load}; "
                  f"{doc['machine'].get('cpu', '')}."]
    if doc.get("quick"):
        lines += ["", "> **Quick run**: a check that the benchmark runs, not a measurement."]
    return lines


def headline(doc: dict) -> list[str]:
    """The README's scale block: the DMPC's closed-loop time in the fleet first, then on its own hardware."""
    return ([f"Koopman-DMPC on the synthetic {doc['topology']} grids from {min(doc['sizes'])} to {max(doc['sizes'])} "
             f"inverters (`benchmarks/results_scale_controllers.json`; medians, load average at the end "
             f"{(doc.get('load_average_end') or ['-'])[0]}):", ""]
            + flatness_lines(doc, bold=False, why="N controllers share the caches of one core; "
                             "[docs/performance.md](docs/performance.md#controllers-against-the-number-of-inverters"
                             "-benchmarksbench_scale_controllerspy)"))


def write_docs_table(doc: dict, docs: Path) -> bool:
    """Replace the generated block of ``docs``; False (nothing written) when it has no marker."""
    text = docs.read_text()
    if MARK not in text:
        return False
    head, _, rest = text.partition(MARK)
    _, _, tail = rest.partition(END)
    docs.write_text(head + MARK + "\n" + "\n".join(markdown_table(doc)) + "\n" + END + tail)
    return True


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controllers", type=Path, default=ROOT / "benchmarks" / "results_scale_controllers.json")
    parser.add_argument("--envs", type=Path, default=None,
                        help="the env's size sweep: benchmarks/results_scale.json (bench_scale.py) when it "
                             "exists, else benchmarks/results_envs.json")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "scale_cost.png")
    parser.add_argument("--docs", type=Path, default=ROOT / "docs" / "performance.md",
                        help="the page whose generated scale-controllers block is rewritten")
    args = parser.parse_args(argv)
    if args.envs is None:
        args.envs = next((p for p in (ROOT / "benchmarks" / "results_scale.json", ROOT / "benchmarks" / "results_envs.json")
                          if p.is_file()), ROOT / "benchmarks" / "results_envs.json")
    print(make_figure(args.controllers, args.envs, args.out))
    if write_docs_table(json.loads(args.controllers.read_text()), args.docs):
        print(f"{args.docs}: scale-controllers table rewritten")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
