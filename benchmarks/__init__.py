"""The project's benchmark tooling, outside the library: the experiment runner over LeRobot's CLIs
(``benchmarks.runner``), the published tables and plots (``benchmarks.report``) and the benchmark
scripts, each run as a module from the repository root, e.g. ``.venv/bin/python -m benchmarks.evidence --help``.
"""
