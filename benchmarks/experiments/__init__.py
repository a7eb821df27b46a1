"""The pre-registered experiments (BENCHMARKS.md), each run as a module from the repository root.

``evidence``: E1/E2's matrix of tasks, demonstrations, seeds and methods, trained and evaluated into a
results root; ``sampler_success``: E3 and E3 powered, faster inference settings against the reference; ``pusht``: E4,
LeRobot's Push-T from scripted demonstrations; ``cue_check``: E5's check without rollouts (how far a chunk
moves when only the cue's pixels change); ``batch_invariance``: an episode's outcome at several eval batch
sizes; ``fallback``: a camera black for a long stretch, the base as
the fallback, on an evidence root's checkpoints; ``episode_stats``: per-episode statistics of
``lerobot-eval`` runs beyond the success rate; ``experts_success``: the scripted experts' success rates.
E.g. ``.venv/bin/python -m benchmarks.experiments.evidence --help``.
"""
