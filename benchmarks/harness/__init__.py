"""The benchmark harness: what the experiments and measurements are built on, and what the tests import.

``runner``: the experiment runner over LeRobot's CLIs (record, train, evaluate, each step a subprocess);
``bootstrap``: the paired hierarchical bootstrap over seeds and episodes; ``report``: the published tables
and plots of an evidence root; ``claims``: the pre-registered claims' verdicts from those roots;
``fr3_async``: the simulated FR3 under LeRobot's async inference (a small FR3 dataset, a checkpoint, the
policy server and robot client as subprocesses, their summaries parsed); ``fr3_reach``: the scripted
two-goal reach recorded from the simulated FR3.
"""
