"""The priority search behind ``lerobot-fdp-search`` (``lerobot_fdp.scripts.search_priority``).

- ``candidates``: the orders to try (by default every split of the dataset's modalities, plus
  DP-DiT) and the ``lerobot-train`` runs that make them, a base shared by the candidates that
  prioritise the same group;
- ``dataset``: what the search reads of the dataset (input keys, the held-out episodes every run
  shares);
- ``runs``: training and evaluation through LeRobot's CLIs, resumable (the one module of the
  package that starts processes);
- ``ranking``: held-out loss and success rankings, and whether they agree;
- ``report``: ``search.md`` and ``search.png``.
"""
