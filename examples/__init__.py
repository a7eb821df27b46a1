"""Runnable examples: the main demo (``./demo.sh``, ``python -m examples.demo``) and an FR3 rollout.

A regular package, so that ``python -m examples.demo`` from the repository root finds this folder
before the ``examples`` namespace folder some dependencies (draccus) install into site-packages.
"""
