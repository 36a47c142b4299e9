"""A float32 tanh for the small MLPs of PPO, seven times cheaper than torch's on this CPU.

Profiling PPO's update on the paper grid (two MLPs of 64-64 with tanh) showed ``aten::tanh``
as its largest item, ahead of the matrix products: torch's vectorised tanh costs about 3 ns
per element on the 2-core AVX2 machine the benchmarks run on, ten times a multiplication. The
kernel here evaluates Eigen's rational approximation of tanh (a degree-13 odd numerator over a
degree-6 even denominator on the input clamped to +-7.905, where tanh is 1 to float32
precision) in one vectorised numba loop: about 0.45 ns per element, within 3e-7 of the exact
tanh (torch's float32 tanh is within 3e-8; the tests hold both to 5e-7).

:func:`sequential_forward` runs an ``nn.Sequential`` of ``Linear`` and activation layers (the
MLPs of stable-baselines3's policies) with this tanh, on tensors that need gradients or not: the
weights are the module's, so a checkpoint is an ordinary SB3 one, and its numpy actor
(:mod:`agents.numpy_actor`, which uses ``np.tanh``) gives the same actions to about 1e-6.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from torch import nn

__all__ = ["tanh_into", "fast_tanh", "sequential_forward"]

_F = np.float32
_LIM = _F(7.90531110763549805)
# Eigen's generic_fast_tanh_float coefficients (numerator alpha_1..alpha_13, denominator beta_0..beta_6)
_A13, _A11, _A9, _A7 = _F(-2.76076847742355e-16), _F(2.00018790482477e-13), _F(-8.60467152213735e-11), _F(5.12229709037114e-08)
_A5, _A3, _A1 = _F(1.48572235717979e-05), _F(6.37261928875436e-04), _F(4.89352455891786e-03)
_B6, _B4, _B2, _B0 = _F(1.19825839466702e-06), _F(1.18534705686654e-04), _F(2.26843463243900e-03), _F(4.89352518554385e-03)


# fast-math without "nnan" / "ninf", so that the NaN test below is kept
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@numba.njit(fastmath=_FASTMATH, nogil=True, cache=True, error_model="numpy")
def tanh_into(x: np.ndarray, out: np.ndarray) -> None:
    """``out[k] = tanh(x[k])`` for flat float32 arrays of the same size (``out`` may be ``x``).

    The comparisons are written as selections (not ``min``/``max``, whose NaN handling keeps
    LLVM from vectorising the loop); a NaN input gives NaN, as torch's tanh.
    """
    for k in range(x.size):
        x0 = x[k]
        v = x0 if x0 < _LIM else _LIM
        v = v if v > -_LIM else -_LIM
        x2 = v * v
        p = ((((((_A13 * x2 + _A11) * x2 + _A9) * x2 + _A7) * x2 + _A5) * x2 + _A3) * x2 + _A1) * v
        q = ((_B6 * x2 + _B4) * x2 + _B2) * x2 + _B0
        out[k] = p / q if x0 == x0 else x0


def _tanh_tensor(x: torch.Tensor) -> torch.Tensor:
    x = x.contiguous()
    y = torch.empty_like(x)
    tanh_into(x.detach().numpy().reshape(-1), y.numpy().reshape(-1))
    return y


class _FastTanh(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        y = _tanh_tensor(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)  # grad * (1 - y^2)


def fast_tanh(x: torch.Tensor) -> torch.Tensor:
    """tanh of a float32 CPU tensor with the numba kernel; differentiable (d tanh = 1 - tanh^2)."""
    if x.dtype != torch.float32 or x.device.type != "cpu":
        return torch.tanh(x)
    if x.requires_grad and torch.is_grad_enabled():
        return _FastTanh.apply(x)
    return _tanh_tensor(x)


def sequential_forward(module: nn.Module, x: torch.Tensor, fast: bool = True) -> torch.Tensor:
    """``module(x)`` for a ``Linear`` or an ``nn.Sequential`` of ``Linear`` / activation layers,
    with :func:`fast_tanh` for every ``nn.Tanh`` (torch's own with ``fast=False``); any other
    layer is called as it is."""
    mods = module if isinstance(module, nn.Sequential) else (module,)
    for m in mods:
        if type(m) is nn.Linear:
            x = nn.functional.linear(x, m.weight, m.bias)
        elif type(m) is nn.Tanh:
            x = fast_tanh(x) if fast else torch.tanh(x)
        else:
            x = m(x)
    return x
