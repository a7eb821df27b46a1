"""The project's benchmark tooling, outside the library, in three groups, each run as modules from the
repository root: ``benchmarks.harness`` (the experiment runner over LeRobot's CLIs, the bootstrap, the
published tables, plots and claims, and the helpers the tests share), ``benchmarks.experiments`` (the
pre-registered experiments, e.g. ``.venv/bin/python -m benchmarks.experiments.evidence --help``) and
``benchmarks.performance`` (the cost and fidelity measurements, e.g.
``.venv/bin/python -m benchmarks.performance.latency --help``). ``logs/`` and ``results/`` hold data.
"""
