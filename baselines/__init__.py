"""Reference controllers of mg-envs: Koopman-DMPC, droop, consensus, NMPC."""
