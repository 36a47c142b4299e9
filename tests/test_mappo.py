"""The MAPPO example (agents.mappo) runs TorchRL's recipe on the batched env: a smoke run whose
episode count and returns are fixed by its settings, its CLI and its argument checks."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from agents.mappo import MappoArgs, check_args, main, make_env, make_modules, train  # noqa: E402

SMOKE = MappoArgs(n_envs=4, n_steps=10, max_cycles=5, iterations=2, minibatch=20, epochs=2, hidden=16)


def test_a_smoke_run_collects_whole_episodes_and_moves_the_networks():
    lines = []
    out = train(SMOKE, log=lines.append)
    # 4 rows x 10 steps per iteration, episodes of 5 steps: 8 episodes end in each iteration
    assert out["agent_steps_per_iteration"] == 4 * 10 * 5 and out["n_agents"] == 5
    assert [r["episodes"] for r in out["history"]] == [8, 8]
    assert [r["agent_steps"] for r in out["history"]] == [200, 400]
    assert all(r["episode_return_mean"] < 0 for r in out["history"])  # minus a cost at every step
    assert out["agent_steps_per_s"] > 0 and 0 < out["collection_share"] < 1 and len(lines) == 2
    torch.manual_seed(SMOKE.seed)
    fresh_policy, fresh_critic = make_modules(SMOKE, make_env(SMOKE))
    for trained, fresh in ((out["policy"], fresh_policy), (out["critic"], fresh_critic)):
        pairs = list(zip(trained.parameters(), fresh.parameters()))
        assert pairs and any(not torch.equal(a, b) for a, b in pairs)
    log_std = [p for name, p in out["policy"].named_parameters() if name.endswith("log_std")]
    assert len(log_std) == 1 and log_std[0].item() != pytest.approx(-1.5, abs=1e-9)


def test_the_cli_writes_the_summary(tmp_path, capsys):
    path = tmp_path / "mappo.json"
    args = ["--n-envs", "2", "--n-steps", "5", "--max-cycles", "5", "--iterations", "2", "--minibatch", "10",
            "--epochs", "1", "--hidden", "8", "--scenario", "faults/trip", "--summary", str(path)]
    assert main(args) == 0
    summary = json.loads(path.read_text())
    assert summary["args"]["scenario"] == "faults/trip" and [r["episodes"] for r in summary["history"]] == [2, 2]
    assert "agent-steps/s (collection and update, from iteration 2 on)" in capsys.readouterr().out


@pytest.mark.parametrize("change, message", [
    ({"n_envs": 0}, r"n_envs=0: expected an integer >= 1"),
    ({"minibatch": 41}, r"minibatch=41 is larger than a batch of n_envs x n_steps = 40 row-steps"),
    ({"gamma": 1.5}, r"gamma=1.5: expected a number in \(0, 1\]"),
    ({"max_cycles": -1}, r"max_cycles=-1: expected an integer >= 1, or 0"),
    ({"entropy_coef": -0.1}, r"entropy_coef=-0.1: expected a number >= 0"),
])
def test_bad_arguments_are_named(change, message):
    from dataclasses import replace

    with pytest.raises(ValueError, match=message):
        check_args(replace(SMOKE, **change))
