"""Property-based tests of the mg-eval command line and of checkpoint files: any argument list
ends in an exit status with one error line (never a traceback, never an "internal error"), and
any corrupt checkpoint is a CheckpointError naming the file."""

from __future__ import annotations

import contextlib
import io
import re
import json
import zipfile
from importlib import resources
from types import SimpleNamespace

import numpy as np
import pytest
from gymnasium.spaces import Box
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.checkpoint_check import CheckpointError, check_spaces, read_metadata
from mg_envs.evaluation import cli

CLI_BUDGET = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                      suppress_health_check=[HealthCheck.too_slow])
BYTES_BUDGET = settings(max_examples=60, deadline=None, derandomize=True, database=None)
ERROR_LINE = r"^mg-eval( \w+)?: error: \S"
SHIPPED = resources.files("agents") / "checkpoints" / "ppo_shared_paper.zip"


def _variant(path, edits=None, drop=()):
    """A copy of the shipped checkpoint with some entries replaced or left out."""
    with zipfile.ZipFile(str(SHIPPED)) as zin, zipfile.ZipFile(path, "w") as zout:
        for name in zin.namelist():
            if name not in drop:
                zout.writestr(name, (edits or {}).get(name, zin.read(name)))
    return path


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_inputs")
    (d / "garbage.zip").write_bytes(bytes(range(256)) * 3)
    (d / "garbage.json").write_bytes(b"\xff\xfe\x00\x81" * 20)
    (d / "nested.json").write_text("[" * 100_000 + "]" * 100_000)
    (d / "initial5.json").write_text(json.dumps({"name": "x", "initial": 5}))
    (d / "folder.json").mkdir()
    _variant(d / "meta_list.zip", {"mg_envs.json": b"[1]"})
    _variant(d / "meta_binary.zip", {"mg_envs.json": b"\xff\xfe\x00"})
    _variant(d / "policy_garbage.zip", {"policy.pth": b"garbage" * 10})
    _variant(d / "no_policy.zip", drop=("policy.pth",))
    return d


def _main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, err.getvalue()


def test_any_argument_list_ends_in_one_error_line_or_success(bad_files, tmp_path):
    files = {k: str(bad_files / k) for k in ("garbage.zip", "garbage.json", "nested.json", "initial5.json",
                                             "folder.json", "meta_list.zip", "policy_garbage.zip")}
    policies = ["droop", "drop", "", "os:getcwd", "mg_envs:nothing", "nosuch.module:x", files["garbage.zip"],
                files["meta_list.zip"], files["policy_garbage.zip"]]
    options = st.sampled_from([
        ["--scenario", "load_step"], ["--scenario", "load_stp"], ["--scenario", "faults/trip"],
        ["--scenario", files["garbage.json"]],
        ["--scenario", files["nested.json"]], ["--scenario", files["initial5.json"]],
        ["--scenario", files["folder.json"]], ["--grid", "small6"], ["--grid", files["garbage.json"]],
        ["--grid", "synthetic_ring_999999999"], ["--grid", "smal6"], ["--preset", "papr"], ["--preset", "stressed"],
        ["--seed", "-1"], ["--seed", "x"], ["--seed", "99999999999999999999"], ["--max-cycles", "0"],
        ["--max-cycles", "1e3"], ["--horizon", "-3"], ["--horizon", "1000000000"], ["--physics", "quantum"], ["--format", "xml"],
        ["--out", "/dev/null/x"], ["--bogus"], ["\x00"],
    ])

    succeeded = []

    @CLI_BUDGET
    @given(command=st.sampled_from(["run", "compare", "reproduce", "list", "nosuch"]),
           policy=st.sampled_from(policies), extra=st.lists(options, max_size=3))
    def check(command, policy, extra):
        argv = [command, policy, "--max-cycles", "2", "--no-plots", "--quiet", "--out", str(tmp_path / "o")]
        if command == "reproduce":
            argv = [command, "--out", str(tmp_path / "r"), "--quiet", "--preset", "nope"]
        code, err = _main(argv + [x for pair in extra for x in pair])
        assert "Traceback" not in err and "internal error" not in err
        if code != 0:
            assert code in (1, 2)
            lines = err.strip().splitlines()
            assert lines and re.match(ERROR_LINE, lines[-1]), err
        else:
            succeeded.append(argv)

    check()
    assert len(succeeded) >= 2  # not everything is refused: some lists were valid, and they ran


VALID_OPTIONS = {  # option -> values that must be accepted
    "--scenario": ["load_step", "line_switch", "random_train", "faults/link_loss"],
    "--preset": ["paper", "stressed"],
    "--seed": ["0", "3", "12345"],
    "--physics": ["phasor", "paper"],
    "--max-cycles": ["1", "3"],
    "--format": ["csv"],
}


@settings(max_examples=12, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(policy=st.sampled_from(["droop", "consensus"]),
       chosen=st.dictionaries(st.sampled_from(sorted(VALID_OPTIONS)), st.integers(0, 100), max_size=4))
def test_every_valid_argument_list_runs_and_writes_its_metrics(tmp_path_factory, policy, chosen):
    out = tmp_path_factory.mktemp("valid")
    extra = [x for key, k in sorted(chosen.items()) for x in (key, VALID_OPTIONS[key][k % len(VALID_OPTIONS[key])])]
    if "--max-cycles" not in chosen:
        extra += ["--max-cycles", "2"]
    code, err = _main(["run", policy, "--no-plots", "--quiet", "--out", str(out)] + extra)
    assert code == 0, err
    runs = [p for p in out.rglob("*.json") if p.name != "summary.json"]
    assert runs, f"no run file under {out}"
    steps = int(VALID_OPTIONS["--max-cycles"][chosen["--max-cycles"] % 2]) if "--max-cycles" in chosen else 2
    for path in runs:
        metrics = json.loads(path.read_text())["metrics"]
        assert metrics["n_steps"] == metrics["n_steps_finite"] == steps
        assert np.isfinite(metrics["v_rms_dev_pct"]) and metrics["v_rms_dev_pct"] >= 0


def test_an_input_error_escaping_the_handlers_is_one_line_and_exit_2(monkeypatch):
    def handler(args):
        raise ValueError("scenario file x.json: initial=5; expected an object")

    parser = cli.build_parser()
    real = parser.parse_args
    monkeypatch.setattr(cli, "build_parser", lambda: SimpleNamespace(
        parse_args=lambda argv: SimpleNamespace(**{**vars(real(argv)), "handler": handler})))
    code, err = _main(["run", "droop"])
    assert code == 2
    assert err == "mg-eval: error: ValueError: scenario file x.json: initial=5; expected an object\n"


# --------------------------------------------------------------------------- checkpoints
@BYTES_BUDGET
@given(content=st.binary(max_size=300))
def test_any_bytes_as_a_checkpoint_are_a_named_error(tmp_path_factory, content):
    path = tmp_path_factory.mktemp("ckpt") / "policy.zip"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"checkpoint .*policy\.zip"):
        read_metadata(path)


@CLI_BUDGET
@given(algo=st.sampled_from(["ppo", "sac", "td3"]), name=st.one_of(st.none(), st.text(max_size=8)),
       agent_id=st.one_of(st.none(), st.booleans()))
def test_every_valid_metadata_is_read_as_written(tmp_path_factory, algo, name, agent_id):
    meta = {"algo": algo} | ({} if name is None else {"name": name}) | ({} if agent_id is None else {"agent_id": agent_id})
    path = _variant(tmp_path_factory.mktemp("ckpt") / "meta.zip", {"mg_envs.json": json.dumps(meta).encode()})
    checked = read_metadata(path)
    assert checked["algo"] == algo and checked.get("name", name) == (name if name is not None else checked.get("name"))
    if agent_id is not None:
        assert checked["agent_id"] is agent_id


@CLI_BUDGET
@given(meta=st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5)),
                         lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                 st.dictionaries(st.sampled_from(["algo", "name", "agent_id", "x"]),
                                                                 inner, max_size=3)), max_leaves=5))
def test_any_metadata_is_checked_or_named(tmp_path_factory, meta):
    path = _variant(tmp_path_factory.mktemp("ckpt") / "meta.zip", {"mg_envs.json": json.dumps(meta).encode()})
    valid = (isinstance(meta, dict) and meta.get("algo") in ("ppo", "sac", "td3") and set(meta) <= {"algo", "name", "agent_id"}
             and isinstance(meta.get("name", ""), str) and isinstance(meta.get("agent_id", True), bool))
    try:
        checked = read_metadata(path)
    except CheckpointError as exc:
        assert not valid, meta  # valid metadata must be read
        assert "mg_envs.json" in str(exc) and str(path) in str(exc)
    else:
        assert checked["algo"] in ("ppo", "sac", "td3")
        assert isinstance(checked.get("name", ""), str) and isinstance(checked.get("agent_id", True), bool)


@pytest.mark.parametrize("name, pattern", [
    ("garbage.zip", r"is not a stable-baselines3 zip file"),
    ("meta_list.zip", r"mg_envs\.json holds list; expected an object"),
    ("meta_binary.zip", r"mg_envs\.json is not valid JSON text \(UnicodeDecodeError\)"),
    ("no_policy.zip", r"lacks the stable-baselines3 entry 'policy\.pth'"),
    ("folder.json", r"is not a file \(SB3 checkpoints are zip files\)"),
])
def test_corrupt_checkpoints_are_named(bad_files, name, pattern):
    with pytest.raises(CheckpointError, match=pattern):
        read_metadata(bad_files / name)


def test_the_shipped_checkpoint_passes_and_a_wrong_shaped_policy_is_named():
    assert read_metadata(str(SHIPPED))["algo"] == "ppo"
    good = SimpleNamespace(observation_space=Box(-1, 1, (23,), np.float32), action_space=Box(-1, 1, (1,), np.float32))
    check_spaces(good, "ok.zip")
    two = SimpleNamespace(observation_space=good.observation_space, action_space=Box(-1, 1, (2,), np.float32))
    with pytest.raises(CheckpointError, match=r"two\.zip: the policy's actions have shape \(2,\); expected \(1,\)"):
        check_spaces(two, "two.zip")
    image = SimpleNamespace(observation_space=Box(0, 1, (4, 4), np.float32), action_space=good.action_space)
    with pytest.raises(CheckpointError, match=r"observations of shape \(4, 4\); expected a flat vector"):
        check_spaces(image, "image.zip")


@pytest.mark.parametrize("name, pattern", [
    ("policy_garbage.zip", r"policy_garbage\.zip: stable-baselines3 cannot load it as PPO \(\w+Error: .*\); "
                           r"the file is corrupt or was not written by python -m agents.train"),
    ("meta_list.zip", r"mg_envs\.json holds list"),
    ("garbage.zip", r"is not a stable-baselines3 zip file"),
])
def test_loading_a_corrupt_checkpoint_is_a_named_error(bad_files, name, pattern):
    pytest.importorskip("stable_baselines3")
    from agents.checkpoint_check import load_checked
    from agents.sb3_policy import load_policy as sb3_load

    with pytest.raises(CheckpointError, match=pattern):
        load_checked(bad_files / name, "auto", sb3_load)


def test_a_checkpoint_whose_metadata_names_another_algorithm_is_a_named_error(tmp_path):
    pytest.importorskip("stable_baselines3")
    from agents.checkpoint_check import load_checked
    from agents.sb3_policy import load_policy as sb3_load

    path = _variant(tmp_path / "sac.zip", {"mg_envs.json": b'{"algo": "sac", "agent_id": true}'})
    with pytest.raises(CheckpointError, match=r"sac\.zip: stable-baselines3 cannot load it as SAC"):
        load_checked(path, "auto", sb3_load)
    good = load_checked(str(SHIPPED), "auto", sb3_load)
    assert good.model.action_space.shape == (1,)
    with pytest.raises(ValueError, match=r"inference='fast'.*; expected one of \('auto', 'numpy', 'sb3'\)"):
        load_checked(str(SHIPPED), "fast", sb3_load)


def test_load_policy_checks_the_checkpoint(bad_files):
    pytest.importorskip("stable_baselines3")
    from agents import load_policy

    with pytest.raises(CheckpointError, match=r"policy_garbage\.zip: stable-baselines3 cannot load it as PPO"):
        load_policy(bad_files / "policy_garbage.zip")
    with pytest.raises(CheckpointError, match=r"meta_binary\.zip: mg_envs\.json is not valid JSON text"):
        load_policy(bad_files / "meta_binary.zip")
    assert load_policy(str(SHIPPED)).model.action_space.shape == (1,)
