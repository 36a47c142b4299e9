"""RLlib's default PPO network with a chosen initial action noise (imports torch and ray).

RLlib's continuous-action head with ``free_log_std=True`` keeps the log standard deviation of
its Gaussian as one free parameter per action dimension, initialised at 0 (sigma = 1, i.e. the
whole action range). The microgrid learns from a smaller start (``log_std_init = -1.5``,
sigma = 0.22, about 3.8 V on the paper's grid; see docs/agents.md), which is what this module
adds: the key ``log_std_init`` of its model config.
"""

from __future__ import annotations

import torch
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule

#: model_config key of the initial log standard deviation (natural log of the action units).
LOG_STD_INIT_KEY = "log_std_init"


class MicrogridPPOModule(DefaultPPOTorchRLModule):
    """DefaultPPOTorchRLModule whose free log-std starts at ``model_config["log_std_init"]``.

    Observations: (B, OBS_DIM) float32 per inverter; action distribution inputs: (B, 2) = mean and
    log standard deviation of the one action (scaled input u_i / u_max, in [-1, 1]).
    """

    def setup(self):
        super().setup()
        config = self.model_config if isinstance(self.model_config, dict) else vars(self.model_config)
        log_std_init = config.get(LOG_STD_INIT_KEY)
        if log_std_init is None:
            return
        if not config.get("free_log_std", False):
            raise ValueError(f"model_config {LOG_STD_INIT_KEY}={log_std_init!r} needs free_log_std=True "
                             "(the log-std is then one parameter that can be initialised)")
        with torch.no_grad():
            self.pi.log_std.fill_(float(log_std_init))
