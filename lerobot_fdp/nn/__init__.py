"""The networks: DiT blocks, the conditioned DiT (DP-DiT and FDP's base), FDP's block-wise residual
and the observation encoders."""
