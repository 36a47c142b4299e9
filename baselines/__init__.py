"""Reference controllers of mg-envs (Koopman-DMPC, droop, consensus, NMPC) and, above them, the
evaluation CLI ``mg-eval`` (:mod:`baselines.cli`) and the paper reproduction (:mod:`baselines.reproduce`)."""
