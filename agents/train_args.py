"""The arguments of a training run (:class:`TrainArgs`, one field per ``python -m agents.train``
option), their checks, the checkpoint's name and the env keywords they give.

Kept apart from the training loops (:mod:`agents.train`) so that the settings can be read,
checked and named without importing torch or stable-baselines3.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mg_envs.sim.reward import RewardWeights

ALGOS = ("ppo", "sac", "td3")
CRITICS = ("shared", "central")
TRAINERS = ("auto", "lean", "sb3")
PRETRAIN = ("none", "dmpc")


@dataclass(frozen=True)
class TrainArgs:
    """Arguments of a training run; each field's help becomes its ``--help`` line."""

    algo: str = field(default="ppo", metadata={"help": "stable-baselines3 algorithm: ppo, sac or td3"})
    critic: str = field(default="shared", metadata={"help": "PPO's critic: shared (sees the inverter's own observation, like the actor) or central (sees the global state)"})
    scenario: str = field(default="random", metadata={"help": "training scenario (the randomized training split by default)"})
    preset: str = field(default="default", metadata={"help": "parameter preset; default: the grid's own default preset (paper on the paper grid)"})
    grid: str = field(default="", metadata={"help": "the grid trained on: a shipped grid's name (ieee33, cigre_mv, ...), a synthetic name (synthetic:ring:100) or a grid file; empty: the paper's IEEE 14-bus grid. On another grid the training reward's cost scale follows its V_ref (a 1 %% voltage error costs about 1 on every grid)"})
    timesteps: int = field(default=1_000_000, metadata={"help": "total agent-steps (every inverter step counts)"})
    n_grids: int = field(default=64, metadata={"help": "microgrids simulated in parallel (n_grids x inverters SB3 envs)"})
    n_steps: int = field(default=64, metadata={"help": "PPO rollout length per env (a rollout is n_steps x n_grids x inverters agent-steps)"})
    batch_size: int = field(default=2048, metadata={"help": "PPO minibatch size"})
    n_epochs: int = field(default=10, metadata={"help": "PPO epochs over each rollout"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam learning rate"})
    gamma: float = field(default=0.98, metadata={"help": "discount factor per control step"})
    seed: int = field(default=0, metadata={"help": "seed of the env generators and of the network initialisation"})
    r_weight: float = field(default=0.2, metadata={"help": "weight R of the (u_k - u_{k-1})^2 term of the training reward (the env default is 5: with exploration noise that large a penalty teaches PPO to park u at a bound, where clipping makes u constant; evaluation always reports the common metrics)"})
    log_std_init: float = field(default=-1.5, metadata={"help": "initial log standard deviation of PPO's Gaussian actions (exp(-1.5) = 0.22, about 3.8 V)"})
    net_arch: str = field(default="64,64", metadata={"help": "hidden layer sizes of PPO's actor and critic MLPs (tanh), comma-separated"})
    trainer: str = field(default="auto", metadata={"help": "PPO's training loop: lean (agents.lean_ppo: SB3's algorithm on the simulator's arrays), sb3 (SB3's own learn) or auto (lean for PPO, sb3 for SAC and TD3)"})
    torch_threads: int = field(default=1, metadata={"help": "torch's intra-op threads (torch.set_num_threads); 1: more gain little for these small networks and slow training down badly when other processes share the cores"})
    reuse_memory: bool = field(default=True, metadata={"help": "let glibc's malloc keep freed large blocks for torch's next tensors instead of an mmap per tensor (agents.lean_ppo.reuse_freed_memory: fewer page faults, faster updates)"})
    pretrain: str = field(default="none", metadata={"help": "none, or dmpc: behaviour cloning and DAgger of the batched Koopman-DMPC into the actor before PPO (agents.imitation)"})
    bc_steps: int = field(default=61_440, metadata={"help": "--pretrain dmpc: agent-steps of DMPC-driven rollouts whose states and DMPC actions form the cloning dataset"})
    dagger_rounds: int = field(default=2, metadata={"help": "--pretrain dmpc: DAgger rounds after cloning (the actor drives, the DMPC labels the states it visits, the actor is refitted on everything)"})
    dagger_steps: int = field(default=40_960, metadata={"help": "--pretrain dmpc: agent-steps of the actor's own rollouts per DAgger round"})
    bc_epochs: int = field(default=20, metadata={"help": "--pretrain dmpc: passes over the dataset per fit of the actor"})
    bc_batch_size: int = field(default=4096, metadata={"help": "--pretrain dmpc: minibatch of the actor's and the critic's fits"})
    bc_lr: float = field(default=1e-3, metadata={"help": "--pretrain dmpc: Adam learning rate of the actor's and the critic's fits"})
    critic_epochs: int = field(default=10, metadata={"help": "--pretrain dmpc: passes over each pretraining rollout fitting the critic to its returns (0: no warm-up)"})
    pretrain_log_std: float = field(default=-3.0, metadata={"help": "--pretrain dmpc: log standard deviation of the actions from the pretraining on (replaces --log-std-init; exp(-3) = 0.05, about 0.8 V: the cloned actor needs far less exploration than a random one)"})
    eval_every: int = field(default=0, metadata={"help": "evaluate the deterministic actor whenever the agent-steps reach a multiple of this (rounded up to whole rollouts; also at the start, after each pretraining phase and at the end) on --eval-episodes fixed episodes of --eval-scenario; 0: no evaluation"})
    eval_episodes: int = field(default=32, metadata={"help": "episodes of each evaluation (seeds 0, 1, ...)"})
    eval_scenario: str = field(default="random_test", metadata={"help": "scenario of the evaluations (the test split by default)"})
    out: str = field(default="", metadata={"help": "checkpoint path (empty: checkpoints/<algo>_<critic>[_<scenario>]_<preset>.zip in the current directory); the policy is named by the file"})

    @property
    def settings_tag(self) -> str:
        """What was trained: algorithm, critic, training scenario unless it is the default
        randomized split, and preset (``ppo-shared-paper``; ``ppo-shared-faults-paper`` for
        ``--scenario faults/random_train``). The shipped checkpoints are registered under these
        tags; a trained checkpoint's policy name is its file's stem, never this tag."""
        tag = "" if self.scenario in ("random", "random_train") else self.scenario.split("/")[0].replace("_", "-")
        return "-".join(part for part in (self.algo, self.critic, tag, grid_tag(self.grid), self.preset_name) if part)

    @property
    def preset_name(self) -> str:
        """The preset that runs: ``preset``, or for ``"default"`` the grid's default preset."""
        if self.preset not in ("", "default"):
            return self.preset
        if self.grid in ("", PAPER_GRID):
            return "paper"
        from mg_envs.grid import load_grid

        return load_grid(self.grid).default_preset or "paper"

    def checkpoint_path(self) -> Path:
        if self.out:
            return Path(self.out)
        return Path("checkpoints") / f"{self.settings_tag.replace('-', '_')}.zip"

    @property
    def name(self) -> str:
        """The policy's name: the checkpoint file's stem (``my_ppo`` for ``--out my_ppo.zip``)."""
        return self.checkpoint_path().stem

    @property
    def loop(self) -> str:
        """The training loop that runs: ``"lean"`` or ``"sb3"`` (``trainer="auto"``: lean for PPO)."""
        if self.trainer == "auto":
            return "lean" if self.algo == "ppo" else "sb3"
        return self.trainer

    @property
    def hidden_sizes(self) -> list[int]:
        """``net_arch`` as a list of layer sizes; ValueError naming it when it is not one."""
        try:
            sizes = [int(x) for x in self.net_arch.split(",")]
        except ValueError:
            sizes = []
        if not sizes or min(sizes) < 1:
            raise ValueError(f"net_arch={self.net_arch!r}: expected comma-separated layer sizes >= 1, e.g. '64,64'")
        return sizes


#: The paper's grid (the default) and the env's cost scale there, V^2.
PAPER_GRID = "ieee14_paper"
PAPER_COST_SCALE_V2 = RewardWeights().cost_scale_v2


def grid_tag(grid: str) -> str:
    """The grid's part of a settings tag: '' for the paper grid, else its name with '-' for '_'
    and ':' (``cigre-mv``, ``synthetic-ring-100``; a file's stem)."""
    if grid in ("", PAPER_GRID):
        return ""
    name = Path(grid).stem if grid.endswith(".json") else grid
    return name.replace("_", "-").replace(":", "-")


def env_keywords(args: TrainArgs) -> dict:
    """The env keywords of a training run: scenario, preset, grid and the training reward's weights.

    On the paper grid the reward is the env's with R = ``r_weight``. On another grid its cost
    scale is the paper's (2.88 V^2, a 1 % error at 170 V) times (V_ref / 170 V)^2, so that the
    same voltage error in per unit costs the same on every grid (a 20 kV grid's raw V^2 cost is
    ten thousand times larger): PPO's value targets and advantages then have the scale its
    defaults are tuned for."""
    keywords: dict = {"scenario": args.scenario, "preset": args.preset_name, "reward_weights": {"r": args.r_weight}}
    if args.grid not in ("", PAPER_GRID):
        import numpy as np

        from mg_envs.grid import load_grid
        from mg_envs.grids.presets import V_REF_PAPER_V, get_preset

        grid = load_grid(args.grid)
        v_ref = float(np.mean(get_preset(args.preset_name, grid).v_ref_v))
        keywords["grid"] = args.grid
        keywords["reward_weights"]["cost_scale_v2"] = PAPER_COST_SCALE_V2 * (v_ref / V_REF_PAPER_V) ** 2
    return keywords


def check_args(args: TrainArgs) -> None:
    """Raise ValueError naming the field for an argument out of range."""
    if args.algo not in ALGOS:
        raise ValueError(f"algo={args.algo!r}: expected one of {ALGOS}")
    if args.critic not in CRITICS:
        raise ValueError(f"critic={args.critic!r}: expected one of {CRITICS}")
    if args.critic == "central" and args.algo != "ppo":
        raise ValueError(f"critic='central' needs algo='ppo' (got algo={args.algo!r})")
    if args.trainer not in TRAINERS:
        raise ValueError(f"trainer={args.trainer!r}: expected one of {TRAINERS}")
    if args.trainer == "lean" and args.algo != "ppo":
        raise ValueError(f"trainer='lean' trains PPO only (got algo={args.algo!r}); use trainer='sb3' or 'auto'")
    if args.pretrain not in PRETRAIN:
        raise ValueError(f"pretrain={args.pretrain!r}: expected one of {PRETRAIN}")
    if args.pretrain != "none" and args.grid not in ("", PAPER_GRID):
        raise ValueError(f"pretrain={args.pretrain!r} with grid={args.grid!r}: the DMPC pretraining uses the "
                         "shipped Koopman models, which exist for the paper grid only; train without --pretrain")
    if args.pretrain != "none" and args.algo != "ppo":
        raise ValueError(f"pretrain={args.pretrain!r} needs algo='ppo' (got algo={args.algo!r})")
    for name in ("timesteps", "n_grids", "n_steps", "batch_size", "n_epochs", "torch_threads", "bc_steps",
                 "bc_epochs", "bc_batch_size", "eval_episodes"):
        value = getattr(args, name)
        if value < 1:
            raise ValueError(f"{name}={value!r}: expected an integer >= 1")
    for name in ("dagger_rounds", "dagger_steps", "critic_epochs", "eval_every"):
        value = getattr(args, name)
        if value < 0:
            raise ValueError(f"{name}={value!r}: expected an integer >= 0")
    if args.pretrain != "none" and args.dagger_rounds > 0 and args.dagger_steps < 1:
        raise ValueError(f"dagger_steps={args.dagger_steps!r}: expected an integer >= 1 with dagger_rounds="
                         f"{args.dagger_rounds}")
    if not args.bc_lr > 0:
        raise ValueError(f"bc_lr={args.bc_lr!r}: expected a positive number")
    args.hidden_sizes  # noqa: B018 (raises for a bad net_arch)
    if not (0 < args.gamma <= 1):
        raise ValueError(f"gamma={args.gamma!r}: expected a number in (0, 1]")
    if not args.learning_rate > 0:
        raise ValueError(f"learning_rate={args.learning_rate!r}: expected a positive number")
    if args.out and Path(args.out).suffix != ".zip":
        raise ValueError(f"out={args.out!r}: expected a path ending in .zip (the actor file and the summary go "
                         "beside it, with the same stem)")
