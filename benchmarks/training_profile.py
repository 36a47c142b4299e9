"""The profiling sections of ``bench_training.py``: ``micro`` (the operations the profile pointed at,
each alone) and ``update_profile`` (one rollout's update under torch's profiler).

Both need the ``rl`` extra (torch); ``bench_training.py`` adds the load average and the settings
to what they return.
"""

from __future__ import annotations

import math
import time

from agents.train import TrainArgs


def _per_call(f, n: int) -> float:
    """CPU seconds per call of ``f`` (process time: steadier than the wall clock under load)."""
    f()
    t0 = time.process_time()
    for _ in range(n):
        f()
    return (time.process_time() - t0) / n


def micro(quick: bool) -> dict:
    import torch

    from agents.fast_tanh import fast_tanh
    from agents.lean_ppo import LeanPPO
    from agents.shared_vec_env import SharedPolicyVecEnv
    from agents.train import make_model

    n = 20 if quick else 200
    x = torch.randn(2048, 64) * 2
    out = {"tanh_elements": x.numel(),
           "torch_tanh_ns_per_element": 1e9 * _per_call(lambda: torch.tanh(x), n) / x.numel(),
           "numba_tanh_ns_per_element": 1e9 * _per_call(lambda: fast_tanh(x), n) / x.numel(),
           "mul_ns_per_element": 1e9 * _per_call(lambda: x * x, n) / x.numel(),
           "numba_tanh_max_abs_error": float((fast_tanh(x).double() - torch.tanh(x.double())).abs().max())}
    model = make_model(TrainArgs(n_grids=1, batch_size=64), SharedPolicyVecEnv(1, scenario="random"))
    params = list(model.policy.parameters())
    for p in params:
        p.grad = torch.randn_like(p)
    for kind, kw in (("for_loop", {"foreach": False}), ("foreach", {"foreach": True}), ("fused", {"fused": True})):
        opt = torch.optim.Adam(params, lr=1e-4, eps=1e-5, **kw)
        out[f"adam_{kind}_us_per_step"] = 1e6 * _per_call(opt.step, n)
    out["clip_grad_norm_us"] = 1e6 * _per_call(lambda: torch.nn.utils.clip_grad_norm_(params, 0.5), n)
    # one PPO gradient step (forward, backward, clipping, Adam) against the minibatch size
    env = SharedPolicyVecEnv(64, scenario="random", reward_weights={"r": 0.2})
    env.seed(0)
    lean = LeanPPO(make_model(TrainArgs(), env), env, seed=0)
    last_v, last_d = lean.collect()
    adv, ret = lean.advantages(last_v, last_d)
    steps = {}
    for mb in (256, 512, 1024, 2048, 4096, 8192):
        lean.batch_size, lean.n_epochs = mb, 1
        total = lean.n_steps * env.num_envs
        per_epoch = _per_call(lambda: lean.update(adv, ret), 1 if quick else 3)
        steps[str(mb)] = {"us_per_gradient_step": 1e6 * per_epoch / math.ceil(total / mb),
                          "us_per_sample": 1e6 * per_epoch / total}
    out["ppo_gradient_step"] = steps
    return out


UPDATE_GROUPS = {
    "matrix products": ("aten::mm", "aten::addmm", "aten::bmm", "aten::linear"),
    "tanh and its backward": ("aten::tanh", "aten::tanh_backward", "_FastTanh"),
    "optimizer and gradient clipping": ("Optimizer.step", "aten::_fused_adam", "aten::linalg_vector_norm",
                                        "aten::_foreach", "aten::norm", "Optimizer.zero_grad"),
    "copies and indexing": ("aten::copy_", "aten::index", "aten::_to_copy", "aten::stack", "aten::cat",
                            "aten::clone", "aten::contiguous"),
}


def update_profile(args: TrainArgs) -> dict:
    """One rollout's update under torch's profiler, self CPU time grouped (µs per sample and epoch)."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from agents.lean_ppo import LeanPPO
    from agents.shared_vec_env import SharedPolicyVecEnv
    from agents.train import make_model

    env = SharedPolicyVecEnv(args.n_grids, scenario=args.scenario, reward_weights={"r": args.r_weight})
    env.seed(0)
    lean = LeanPPO(make_model(args, env), env, seed=0)
    last_v, last_d = lean.collect()
    adv, ret = lean.advantages(last_v, last_d)
    lean.update(adv, ret)
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        lean.update(adv, ret)
    wall = time.perf_counter() - t0
    samples = lean.n_steps * env.num_envs * lean.n_epochs
    groups = dict.fromkeys([*UPDATE_GROUPS, "other torch ops"], 0.0)
    for ev in prof.key_averages():
        key = next((g for g, names in UPDATE_GROUPS.items() if any(ev.key.startswith(n) for n in names)),
                   "other torch ops")
        groups[key] += ev.self_cpu_time_total  # µs
    profiled = sum(groups.values())
    return {"samples_x_epochs": samples,
            "us_per_sample_epoch": {k: v / samples for k, v in groups.items()},
            "profiled_us_per_sample_epoch": profiled / samples,
            "wall_us_per_sample_epoch_under_profiler": 1e6 * wall / samples}
