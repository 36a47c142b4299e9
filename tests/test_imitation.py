"""Imitation of the batched Koopman-DMPC: its labels on the learner's states, behaviour cloning,
DAgger and ``agents.train --pretrain dmpc``, on tiny budgets."""

import json
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from agents.evaluation import EvalSpec  # noqa: E402
from agents.imitation import DmpcExpert, actor_mse, fit_actor, follow_applied_inputs, pretrain  # noqa: E402
from agents.lean_ppo import LeanPPO  # noqa: E402
from agents.shared_vec_env import SharedPolicyVecEnv  # noqa: E402
from agents.train import TrainArgs, make_model, train  # noqa: E402

TINY = TrainArgs(n_grids=4, n_steps=32, batch_size=640, n_epochs=2, pretrain="dmpc", bc_steps=1920, dagger_rounds=2,
                 dagger_steps=640, bc_epochs=30, bc_batch_size=256, critic_epochs=2)


def lean_of(args: TrainArgs, seed: int = 0) -> LeanPPO:
    env = SharedPolicyVecEnv(args.n_grids, scenario=args.scenario, preset=args.preset_name,
                             reward_weights={"r": args.r_weight})
    env.seed(seed)
    return LeanPPO(make_model(replace(args, seed=seed), env), env, seed=seed)


def dmpc_states(seed: int, rollouts: int = 2):
    """States of DMPC-driven episodes of the training split and the DMPC's actions there."""
    lean = lean_of(TINY, seed)
    lean.reset()
    expert = DmpcExpert(lean.env)
    expert.start()
    obs, lab = [], []
    for _ in range(rollouts):
        lean.collect(expert=expert, expert_acts=True)
        obs.append(lean.buf_obs.reshape(-1, lean.buf_obs.shape[-1]).clone())
        lab.append(lean.buf_label.reshape(-1).clone())
    return torch.cat(obs), torch.cat(lab)


def test_the_dmpc_follows_the_inputs_the_learner_applied():
    """A learner holds u = 0.3 u_max on the paper's load step (voltages above V_ref). The DMPC,
    whose input is penalised in its moves, labels a move from the held input towards its own
    optimum (near zero here): between 0 and 0.3 at every inverter. Left with its own memory
    (the inputs it chose, never applied), its disturbance estimate absorbs the mismatch and its
    labels run away below -0.4."""
    def labels(follow: bool) -> np.ndarray:
        env = SharedPolicyVecEnv(1, scenario="load_step", reward_weights={"r": 0.2})
        env.seed(0)
        obs = env.reset()
        expert = DmpcExpert(env)
        expert.start()
        held = np.full(5, 0.3, np.float32)
        for _ in range(12):
            lab = expert.label(obs)
            obs, _, term, trunc, _ = env.step_arrays(held)
            if follow:
                expert.after_step(term | trunc)
                np.testing.assert_allclose(expert.policy.u_v, env.core.u, rtol=0, atol=1e-12)
        return lab

    followed, own = labels(True), labels(False)
    assert np.all((followed > 0.0) & (followed < 0.3))
    assert np.all(own < -0.4)


def test_following_the_dmpcs_own_inputs_changes_nothing():
    """When the input applied is the DMPC's own, the correction is nil: the DMPC that follows
    the applied inputs labels exactly the actions of the DMPC that drives (to float32)."""
    env = SharedPolicyVecEnv(2, scenario="random", reward_weights={"r": 0.2})
    env.seed(5)
    obs = env.reset()
    driver, follower = DmpcExpert(env), DmpcExpert(env)
    driver.start()
    follower.start()
    for _ in range(40):
        act, lab = driver.label(obs), follower.label(obs)
        np.testing.assert_allclose(lab, act, atol=1e-6)
        obs, _, term, trunc, _ = env.step_arrays(act)
        driver.policy.reset_rows(term | trunc)  # the driver keeps its own memory
        follower.after_step(term | trunc)


def test_follow_applied_inputs_shifts_the_predictions_by_the_input_gain():
    from baselines.batched_dmpc_kernel import _S_PRED_N, _S_PRED_V

    env = SharedPolicyVecEnv(1, scenario="load_step")
    env.seed(0)
    obs = env.reset()
    expert = DmpcExpert(env)
    expert.start()
    expert.label(obs)
    dmpc = expert.policy
    before = dmpc._state.copy()
    u = before[:, :, 0] + np.array([1.0, -2.0, 0.5, 0.0, 3.0])
    follow_applied_inputs(dmpc, u)
    du = u - before[:, :, 0]
    np.testing.assert_allclose(dmpc.u_v, u)
    np.testing.assert_allclose(dmpc._state[:, :, _S_PRED_V] - before[:, :, _S_PRED_V], dmpc._cb[:, 0] * du, atol=1e-12)
    np.testing.assert_allclose(dmpc._state[:, :, _S_PRED_N] - before[:, :, _S_PRED_N], dmpc._cb[:, 1] * du, atol=1e-12)


def test_cloning_cuts_the_action_error_to_the_dmpc_on_held_out_states():
    """Fitted on 1,280 DMPC-labelled states, the actor's actions on 1,280 states of other
    episodes (another seed) are more than 100 times closer to the DMPC's (mean squared error)."""
    obs, lab = dmpc_states(seed=0)
    held_obs, held_lab = dmpc_states(seed=100)
    lean = lean_of(TINY, 0)
    before = actor_mse(lean.policy, held_obs, held_lab)
    fit_actor(lean.policy, obs, lab, epochs=60, batch_size=256, lr=1e-3, gen=torch.Generator().manual_seed(0))
    after = actor_mse(lean.policy, held_obs, held_lab)
    assert after < before / 100, (before, after)


def test_dagger_grows_the_dataset_with_the_learners_states_and_the_clone_beats_a_random_actor():
    lean = lean_of(TINY, 0)
    spec = EvalSpec("random_test", 4, reward_weights={"r": TINY.r_weight})
    untrained = spec(lean.policy)["returns"].mean()
    summary = pretrain(lean, TINY)
    per_rollout = TINY.n_steps * lean.env.num_envs
    phases = summary["phases"]
    assert [p["phase"] for p in phases] == ["bc", "dagger1", "dagger2"]
    assert [p["dataset"] for p in phases] == [3 * per_rollout, 4 * per_rollout, 5 * per_rollout]
    assert [p["agent_steps"] for p in phases] == [3 * per_rollout, per_rollout, per_rollout]
    assert lean.model.num_timesteps == summary["agent_steps"] == 5 * per_rollout
    # the DAgger rollouts were the learner's: its actions, not the DMPC's labels
    assert float((lean.buf_act - lean.buf_label).abs().mean()) > 1e-3
    assert float(lean.policy.log_std.detach()) == TINY.pretrain_log_std
    assert all(p["actor_mse_after_fit"] < p["actor_mse_before_fit"] for p in phases)
    cloned = spec(lean.policy)["returns"].mean()
    assert cloned > untrained + 1.0, (untrained, cloned)


def test_train_with_pretraining_counts_every_env_step_and_records_the_curve(tmp_path):
    args = replace(TINY, timesteps=5 * 640 + 1280, eval_every=640, eval_episodes=2, out=str(tmp_path / "bc.zip"))
    out = train(args, progress=False)
    summary = json.loads(out.with_suffix(".train.json").read_text())
    assert summary["agent_steps"] == 5 * 640 + 1280 and summary["pretrain"]["agent_steps"] == 5 * 640
    curve = summary["evaluation"]["curve"]
    assert [c[3] for c in curve] == ["start", "bc", "dagger1", "dagger2", "ppo", "ppo"]
    assert [c[0] for c in curve] == [0, 1920, 2560, 3200, 3840, 4480]
    assert summary["evaluation"]["seeds"] == [0, 1]
    from agents import load_policy

    policy = load_policy(out)
    assert policy.name == "bc" and out.with_suffix(".npz").is_file()


@pytest.mark.parametrize("trainer", ["lean", "sb3"])
def test_the_bar_names_the_pretraining_phases_with_either_loop(tmp_path, capsys, trainer):
    from agents.train import main as train_main

    # SB3's learn restarts the episodes after the pretraining: 4 rollouts of 32 steps end one (100 steps)
    assert train_main(["--timesteps", "4480", "--n-grids", "4", "--n-steps", "32", "--batch-size", "640",
                       "--n-epochs", "1", "--pretrain", "dmpc", "--bc-steps", "1280", "--dagger-rounds", "1",
                       "--dagger-steps", "640", "--bc-epochs", "2", "--critic-epochs", "1", "--trainer", trainer,
                       "--out", str(tmp_path / "p.zip")]) == 0
    bar = capsys.readouterr().err.replace("\r", "\n")
    assert "training p [bc]" in bar and "training p [dagger1]" in bar
    assert "training p: 100%" in bar and "agent-steps/s" in bar and "mean episode return -" in bar
    summary = json.loads((tmp_path / "p.train.json").read_text())
    assert summary["loop"] == trainer and summary["agent_steps"] == 4480
    assert summary["pretrain"]["agent_steps"] == 1920
