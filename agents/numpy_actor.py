"""The deterministic actor of a stable-baselines3 policy as plain numpy, for fast inference.

``model.predict(obs, deterministic=True)`` spends most of its time outside the network: it
converts the observation to a tensor, switches the module to eval mode, builds a distribution
object and converts back. For the small MLPs this package trains (two layers of 64), the
network itself is a few matrix products. :class:`NumpyActor` holds the actor's weights,
extracted once, and evaluates exactly what the deterministic ``predict`` evaluates:

* PPO / A2C (``ActorCriticPolicy`` with a diagonal Gaussian): ``action_net(policy_net(obs))``,
  the mean action, then clipped to the action space (SB3 clips when it does not squash);
* SAC: ``tanh(mu(latent_pi(obs)))``, the mode of the squashed Gaussian, then rescaled from
  [-1, 1] to the action space;
* TD3: ``mu(obs)`` (its last layer is a tanh), then rescaled from [-1, 1] to the action space.

Supported layers: ``Linear``, ``Tanh``, ``ReLU``, ``LeakyReLU``, ``Identity``; the features
extractor must be SB3's ``FlattenExtractor`` on a flat ``Box``. Anything else (state-dependent
exploration, image or dict observations, other activations) raises :class:`UnsupportedActor`
naming it; :class:`agents.sb3_policy.SB3Policy` then uses SB3's own ``predict``.

The arithmetic is float32, as in torch's forward pass (float64 was measured 30 % slower for
these sizes); only the order of the sums differs, so the actions agree with SB3's to about
1e-7 (tests hold them to 1e-6).

:meth:`NumpyActor.save` writes the extracted weights as a ``.npz`` file (plain arrays, no
pickle) and :meth:`NumpyActor.load` reads them back without torch or stable-baselines3: the
shipped checkpoints carry such a file beside each ``.zip`` (``python -m agents.export_actors``),
so their inference needs numpy only.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

__all__ = ["NumpyActor", "UnsupportedActor", "ActorFileError", "ACTOR_FORMAT"]

#: ``format`` of the metadata in a saved actor file (:meth:`NumpyActor.save`).
ACTOR_FORMAT = "mg_envs-numpy-actor-1"
OUTPUTS = ("clip", "tanh_rescale", "rescale")


class ActorFileError(ValueError):
    """A saved actor file (``.npz``) is missing, corrupt or not written by :meth:`NumpyActor.save`."""


class UnsupportedActor(TypeError):
    """The policy's actor has a part that :class:`NumpyActor` does not reproduce."""


def _tanh(x: np.ndarray) -> np.ndarray:
    return np.tanh(x, out=x)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, out=x)


@dataclass(frozen=True)
class _Layer:
    weight: np.ndarray  # (n_in, n_out) float32: x @ weight, i.e. torch's W transposed
    bias: np.ndarray  # (n_out,) float32 or, with fixed inputs folded in, (n_rows, n_out)
    activation: object  # None or a function applied in place


class NumpyActor:
    """``obs (B, obs_dim) -> actions (B, act_dim)`` (float32), SB3's deterministic actions.

    Build it with :meth:`from_sb3`. Attributes: ``obs_dim``, ``act_dim``, ``output``
    (``"clip"`` or ``"tanh_rescale"`` / ``"rescale"``), ``low``, ``high`` (the action bounds).
    """

    def __init__(self, layers: list[_Layer], output: str, low: np.ndarray, high: np.ndarray):
        self.layers = layers
        self.output = output
        self.low, self.high = low.astype(np.float32), high.astype(np.float32)
        self.obs_dim = layers[0].weight.shape[0]
        self.act_dim = layers[-1].weight.shape[1]
        uniform = bool(np.all(self.low == self.low[0]) and np.all(self.high == self.high[0]))
        # clip with Python floats when every dimension has the same bounds (cheaper than arrays)
        self._bounds = (float(self.low[0]), float(self.high[0])) if uniform else (self.low, self.high)
        self._dot = np.dot

    # ---------------------------------------------------------------- extraction
    @classmethod
    def from_sb3(cls, model) -> NumpyActor:
        """The actor of an SB3 ``PPO``, ``A2C``, ``SAC`` or ``TD3`` model (or of its ``policy``)."""
        from gymnasium import spaces
        from stable_baselines3.common import distributions as dist
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.torch_layers import FlattenExtractor

        policy = getattr(model, "policy", model)
        if not isinstance(policy.action_space, spaces.Box):
            raise UnsupportedActor(f"action space {policy.action_space}: only Box actions are supported")
        if not isinstance(policy.observation_space, spaces.Box) or len(policy.observation_space.shape) != 1:
            raise UnsupportedActor(f"observation space {policy.observation_space}: only flat Box observations")
        low, high = policy.action_space.low, policy.action_space.high
        # Exact classes only: a subclass may change the forward pass (e.g. slice the observation).
        if type(policy) is ActorCriticPolicy:  # PPO's and A2C's MlpPolicy
            if not isinstance(policy.pi_features_extractor, FlattenExtractor):
                raise UnsupportedActor(f"features extractor {type(policy.pi_features_extractor).__name__}")
            if type(policy.action_dist) is not dist.DiagGaussianDistribution or policy.squash_output:
                raise UnsupportedActor(f"action distribution {type(policy.action_dist).__name__} "
                                       f"(squash_output={policy.squash_output}); only a plain diagonal Gaussian")
            layers = _sequential(policy.mlp_extractor.policy_net) + _sequential(policy.action_net)
            return cls._checked(layers, "clip", low, high, policy)
        from stable_baselines3.sac.policies import Actor as SacActor
        from stable_baselines3.sac.policies import SACPolicy
        from stable_baselines3.td3.policies import Actor as Td3Actor
        from stable_baselines3.td3.policies import TD3Policy

        actor = getattr(policy, "actor", None)
        kind = {SACPolicy: "sac", TD3Policy: "td3"}.get(type(policy))
        if kind is None or type(actor) not in (SacActor, Td3Actor):
            raise UnsupportedActor(f"policy {type(policy).__name__}: expected SB3's own ActorCriticPolicy "
                                   "(PPO, A2C), SACPolicy or TD3Policy")
        if not isinstance(actor.features_extractor, FlattenExtractor):
            raise UnsupportedActor(f"features extractor {type(actor.features_extractor).__name__}")
        if kind == "sac":
            if actor.use_sde:
                raise UnsupportedActor("SAC with state-dependent exploration (use_sde=True)")
            layers, output = _sequential(actor.latent_pi) + _sequential(actor.mu), "tanh_rescale"
        else:
            layers, output = _sequential(actor.mu), "rescale"  # TD3: mu ends with its own tanh
        return cls._checked(layers, output, low, high, policy)

    @classmethod
    def _checked(cls, layers, output, low, high, policy) -> NumpyActor:
        obs_dim, act_dim = policy.observation_space.shape[0], int(np.prod(policy.action_space.shape))
        if layers[0].weight.shape[0] != obs_dim or layers[-1].weight.shape[1] != act_dim:
            raise UnsupportedActor(f"the network maps {layers[0].weight.shape[0]} inputs to "
                                   f"{layers[-1].weight.shape[1]} outputs but the spaces have {obs_dim} and {act_dim}")
        return cls(layers, output, low.reshape(-1), high.reshape(-1))

    # ---------------------------------------------------------------- files
    def save(self, path: "str | Path", meta: dict | None = None) -> Path:
        """Write the actor to ``path`` (``.npz``: arrays ``w<k>``, ``b<k>``, ``low``, ``high`` and a JSON
        ``meta`` entry with ``format``, ``output``, the activations and ``meta``'s keys)."""
        if any(np.ndim(layer.bias) != 1 for layer in self.layers):
            raise ValueError("an actor with fixed inputs folded in (fixing_inputs) cannot be saved; save the original")
        acts = []
        for layer in self.layers:
            act = layer.activation
            if act is None:
                acts.append("identity")
            elif act is _tanh:
                acts.append("tanh")
            elif act is _relu:
                acts.append("relu")
            else:  # partial(_leaky, slope=...)
                acts.append(f"leaky_relu:{act.keywords['slope']!r}")
        info = {**(meta or {}), "format": ACTOR_FORMAT, "output": self.output, "activations": acts}
        arrays = {f"w{k}": layer.weight for k, layer in enumerate(self.layers)}
        arrays |= {f"b{k}": layer.bias for k, layer in enumerate(self.layers)}
        arrays |= {"low": self.low, "high": self.high, "meta": np.array(json.dumps(info, sort_keys=True))}
        path = Path(path)
        # written entry by entry with a fixed time stamp, so the same actor gives the same bytes
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for key in sorted(arrays):
                info_ = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info_.compress_type = zipfile.ZIP_DEFLATED
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
                zf.writestr(info_, buf.getvalue())
        return path

    @classmethod
    def load(cls, path: "str | Path") -> tuple[NumpyActor, dict]:
        """The actor saved at ``path`` and its metadata (the ``meta`` given to :meth:`save` plus
        ``format``, ``output``, ``activations``); :class:`ActorFileError` naming the file and the
        problem otherwise. Needs numpy only."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"actor file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError) as exc:
            raise ActorFileError(f"actor file {path} is not a .npz file written by NumpyActor.save ({exc})") from None
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except (KeyError, json.JSONDecodeError):
            raise ActorFileError(f"actor file {path} has no valid meta entry; write it with NumpyActor.save") from None
        if not isinstance(meta, dict) or meta.get("format") != ACTOR_FORMAT:
            got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise ActorFileError(f"actor file {path}: format {got!r}; expected {ACTOR_FORMAT!r}")
        acts, output = meta.get("activations"), meta.get("output")
        if output not in OUTPUTS or not isinstance(acts, list) or not acts:
            raise ActorFileError(f"actor file {path}: output {output!r} / activations {acts!r}; expected one of "
                                 f"{OUTPUTS} and a list of activations")
        layers = []
        for k, name in enumerate(acts):
            w, b = arrays.get(f"w{k}"), arrays.get(f"b{k}")
            if w is None or b is None or w.ndim != 2 or b.shape != (w.shape[1],) or (
                    layers and layers[-1].weight.shape[1] != w.shape[0]):
                raise ActorFileError(f"actor file {path}: layer {k} is missing or its weights do not chain "
                                     "with the previous layer's")
            layers.append(_Layer(np.ascontiguousarray(w, dtype=np.float32), b.astype(np.float32), _activation(name, path)))
        low, high = arrays.get("low"), arrays.get("high")
        if low is None or high is None or low.shape != high.shape or low.size != layers[-1].weight.shape[1]:
            raise ActorFileError(f"actor file {path}: action bounds low/high missing or not one per action")
        return cls(layers, output, low, high), meta

    # ---------------------------------------------------------------- evaluation
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions ``(B, act_dim)`` float32 for observations ``(B, obs_dim)``."""
        a = np.asarray(obs, dtype=np.float32)
        dot = self._dot
        for layer in self.layers:
            a = dot(a, layer.weight)
            a += layer.bias
            if layer.activation is not None:
                layer.activation(a)
        if self.output == "clip":
            return a.clip(*self._bounds, out=a)
        if self.output == "tanh_rescale":
            np.tanh(a, out=a)
        # SB3's unscale_action, in float32 like its numpy arrays
        return self.low + (np.float32(0.5) * (a + np.float32(1.0)) * (self.high - self.low))

    def fixing_inputs(self, start: int, values: np.ndarray) -> NumpyActor:
        """The same actor for observations without the input columns ``start..``, which are
        fixed to ``values`` row by row (``(n_rows, k)``; e.g. one-hot agent ids, one row per
        agent): the first layer's bias becomes a ``(n_rows, n_out)`` matrix, so the actor then
        takes exactly ``n_rows`` observations of ``start`` columns."""
        values = np.asarray(values, dtype=np.float32)
        first = self.layers[0]
        if values.ndim != 2 or start + values.shape[1] != self.obs_dim:
            raise ValueError(f"expected fixed inputs of shape (n_rows, {self.obs_dim - start}) for columns "
                             f"{start}..{self.obs_dim - 1} but found shape {values.shape}")
        bias = first.bias + values @ first.weight[start:]
        layers = [_Layer(np.ascontiguousarray(first.weight[:start]), bias, first.activation), *self.layers[1:]]
        return NumpyActor(layers, self.output, self.low, self.high)


def _sequential(module) -> list[_Layer]:
    """Linear layers of a torch module (a Sequential or a single Linear), each with the
    activation that follows it."""
    import torch.nn as nn

    mods = list(module) if isinstance(module, nn.Sequential) else [module]
    layers: list[_Layer] = []
    for m in mods:
        if isinstance(m, nn.Linear):
            w = np.ascontiguousarray(m.weight.detach().cpu().numpy().astype(np.float32).T)
            b = (m.bias.detach().cpu().numpy().astype(np.float32).copy() if m.bias is not None
                 else np.zeros(w.shape[1], dtype=np.float32))
            layers.append(_Layer(w, b, None))
            continue
        if not layers or layers[-1].activation is not None:
            raise UnsupportedActor(f"module {m!r} does not follow a Linear layer")
        if isinstance(m, nn.Identity):
            continue
        if isinstance(m, nn.Tanh):
            act = _tanh
        elif isinstance(m, nn.ReLU):
            act = _relu
        elif isinstance(m, nn.LeakyReLU):
            act = partial(_leaky, slope=float(m.negative_slope))
        else:
            raise UnsupportedActor(f"activation {type(m).__name__}; supported: Tanh, ReLU, LeakyReLU, Identity")
        layers[-1] = _Layer(layers[-1].weight, layers[-1].bias, act)
    if not layers:
        raise UnsupportedActor(f"module {module!r} has no Linear layer")
    return layers


def _activation(name: str, path) -> object:
    if name == "identity":
        return None
    if name == "tanh":
        return _tanh
    if name == "relu":
        return _relu
    if isinstance(name, str) and name.startswith("leaky_relu:"):
        try:
            return partial(_leaky, slope=float(name.split(":", 1)[1]))
        except ValueError:
            pass
    raise ActorFileError(f"actor file {path}: activation {name!r}; expected identity, tanh, relu or leaky_relu:<slope>")


def _leaky(x: np.ndarray, slope: float) -> np.ndarray:
    neg = x < 0
    x[neg] *= slope
    return x
