"""The checkpoints shipped with ``agents`` as named policies for ``mg-eval`` (group ``mg_envs.policies``).

pyproject.toml registers ``ppo-shared-paper = "agents.shipped:ppo_shared_paper"`` and the like,
so ``mg-eval run ppo-shared-paper`` works on a plain install: the file is found with
:mod:`importlib.resources` inside the installed package (a wheel has no repository folder) and
loaded once per command through :func:`agents.load_policy`, which runs the actor file beside the
checkpoint (``.npz``, numpy only) when torch is not installed and SB3's model (the same weights,
the same numpy forward pass) when it is. Importing this module imports no torch.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from mg_envs.evaluation import EvaluationError, PolicyRequest, policy_factory

#: Registered name -> (checkpoint file in agents/checkpoints, the preset it was trained on).
SHIPPED = {
    "ppo-shared-paper": ("ppo_shared_paper.zip", "paper"),
    "ppo-shared-stressed": ("ppo_shared_stressed.zip", "stressed"),
    "ppo-central-paper": ("ppo_central_paper.zip", "paper"),
    "ppo-central-stressed": ("ppo_central_stressed.zip", "stressed"),
    "ppo-shared-faults-paper": ("ppo_shared_faults_paper.zip", "paper"),
    "ppo-shared-faults-stressed": ("ppo_shared_faults_stressed.zip", "stressed"),
}
#: The checkpoints trained on other grids (``benchmarks/grid_agents.py --train``): registered name ->
#: (file, preset, grid). Each grid's randomized training split on its default preset.
GRID_SHIPPED = {
    f"ppo-{critic}-{grid.replace('_', '-')}": (f"ppo_{critic}_{grid}.zip", preset, grid)
    for grid, preset in (("ieee33", "nominal"), ("cigre_lv", "nominal"), ("cigre_mv", "nominal"),
                         ("synthetic_feeder_100", "paper"))
    for critic in ("shared", "central")
}
SHIPPED.update({name: entry[:2] for name, entry in GRID_SHIPPED.items()})


def checkpoint_path(name: str) -> Path:
    """The installed file of the shipped checkpoint ``name`` (a key of :data:`SHIPPED`)."""
    if name not in SHIPPED:
        raise ValueError(f"name={name!r}; expected a shipped checkpoint: {', '.join(SHIPPED)}")
    ref = resources.files("agents") / "checkpoints" / SHIPPED[name][0]
    if not ref.is_file():
        raise EvaluationError(f"policy {name}: the installed agents package has no checkpoints/{SHIPPED[name][0]}")
    return Path(str(ref))


def _check_grid(name: str, grid) -> None:
    """EvaluationError unless ``grid`` is the grid the checkpoint ``name`` was trained on."""
    from mg_envs.grid import load_grid

    trained_on = GRID_SHIPPED[name][2]
    if grid is None or load_grid(grid).name != load_grid(trained_on).name:
        raise EvaluationError(f"policy {name} acts on grid {trained_on} only (its actor tells the "
                              f"{load_grid(trained_on).n_inverters} inverters apart by their ids); got grid "
                              f"{grid or 'ieee14_paper (the default)'}: pass --grid {trained_on}")


def _shipped(name: str, description: str):
    @policy_factory(description)
    def make(request: PolicyRequest):
        if name in GRID_SHIPPED:
            _check_grid(name, request.grid)
        cache = request.shared.setdefault("agents.shipped", {})
        if name not in cache:
            from agents import load_policy

            cache[name] = load_policy(checkpoint_path(name))
        trained_on = SHIPPED[name][1]
        if request.preset != trained_on:
            request.log(f"note: {name} was trained on preset {trained_on}; running it on {request.preset}")
        return cache[name]

    make.__name__ = make.__qualname__ = name.replace("-", "_")
    return make


ppo_shared_paper = _shipped("ppo-shared-paper", "shipped PPO checkpoint, shared actor-critic, trained on the "
                                                "paper preset")
ppo_shared_stressed = _shipped("ppo-shared-stressed", "shipped PPO checkpoint, shared actor-critic, trained on the "
                                                      "stressed preset")
ppo_central_paper = _shipped("ppo-central-paper", "shipped PPO checkpoint, shared actor with a centralised critic, "
                                                  "trained on the paper preset")
ppo_central_stressed = _shipped("ppo-central-stressed", "shipped PPO checkpoint, shared actor with a centralised "
                                                        "critic, trained on the stressed preset")
ppo_shared_faults_paper = _shipped("ppo-shared-faults-paper", "shipped PPO checkpoint, shared actor-critic, trained "
                                                              "on the random fault split, paper preset")
ppo_shared_faults_stressed = _shipped("ppo-shared-faults-stressed", "shipped PPO checkpoint, shared actor-critic, "
                                                                    "trained on the random fault split, stressed preset")


def _grid_factory(name: str):
    critic, grid = name.split("-")[1], GRID_SHIPPED[name][2]
    what = "shared actor-critic" if critic == "shared" else "shared actor with a centralised critic"
    return _shipped(name, f"shipped PPO checkpoint, {what}, trained on grid {grid}'s randomized training split")


for _name in GRID_SHIPPED:
    globals()[_name.replace("-", "_")] = _grid_factory(_name)
