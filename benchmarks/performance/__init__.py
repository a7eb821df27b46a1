"""The performance measurements: what FDP costs and how faithfully it runs, against DP-DiT where it has one.

Training and inference cost (``speed``, ``latency``, ``eval_speed``, ``training_profile``,
``training_memory``, ``resolution``), data loading (``data_speed``, ``delta_query_cache``,
``draws_speed``), fidelity (``precision``: bfloat16 training against float32; ``inference_fidelity``: what
an inference setting changes in a chunk) and deployment on the simulated FR3 (``async_rate``,
``chunk_boundaries``), each run as a module from the repository root, e.g.
``.venv/bin/python -m benchmarks.performance.latency --help``.
"""
