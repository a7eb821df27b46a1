"""The methods the runner trains and compares, and their names in tables and plots.

Kept apart from :mod:`benchmarks.harness.runner` so that :mod:`benchmarks.harness.report` reads and
writes results without importing LeRobot.
"""

# How each one is trained: benchmarks.harness.runner. FDP variants and PoCo share one base run per priority.
METHODS = ("dp_dit", "diffusion", "poco", "cfg", "fdp_output", "fdp_blockwise", "fdp_base", "dp_dit_equal")
DEFAULT_METHODS = METHODS[:6]  # what benchmarks.experiments.evidence trains unless --methods says otherwise
LABELS = {
    "dp_dit": "DP-DiT",
    "dp_dit_equal": "DP-DiT, FDP's total updates",  # 2 x the steps: FDP's base plus its residual
    "fdp_base": "FDP base alone",  # the base FDP's residual is trained over, tested as a policy
    "diffusion": "LeRobot diffusion (UNet)",
    "poco": "PoCo (lambda=0.1)",
    "cfg": "CFG (w=0.1)",
    "fdp_output": "FDP output",
    "fdp_blockwise": "FDP blockwise",
    "fdp_blockwise_adapted": "FDP blockwise, residual adapted to the shift",
    "dp_dit_adapted": "DP-DiT, fine-tuned to the shift",
}
PRIORITY_FREE = ("dp_dit", "dp_dit_equal", "diffusion")  # methods that condition jointly: no priority order

__all__ = ["DEFAULT_METHODS", "LABELS", "METHODS", "PRIORITY_FREE"]
