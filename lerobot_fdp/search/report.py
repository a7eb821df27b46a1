"""The priority search's table (``search.md``) and picture (``search.png``), drawn from the state
that ``search.json`` holds (``lerobot_fdp.scripts.search_priority``).

The picture's left panel is each candidate's held-out loss over the updates its composed model has
had: an FDP candidate's base run (dashed: the base alone, on the prioritised group), then from the
base checkpoint its residual took (where the composed model starts: the residual is zero-initialised)
the composed model (solid: base + residual); DP-DiT over its own run. The chosen checkpoint is
ringed. The right panels are bars of the ranked metrics.
"""

from __future__ import annotations

from pathlib import Path


def markdown(state: dict) -> str:
    """The table, best held-out loss first, with the budget and the agreement line."""
    budget, dataset, evaluation = state["budget"], state["dataset"], state["evaluation"]
    lines = [
        f"# Priority search on `{dataset['repo_id']}`",
        "",
        f"Budget: {budget['steps']} steps per network, batch {budget['batch_size']}, seed {budget['seed']}, "
        f"validated and checkpointed every {budget['validate_every']} steps; policy flags: "
        + (" ".join(f"`{flag}`" for flag in budget["policy_flags"]) or "(defaults)") + ".",
        (f"Held out by every run (`--dataset.eval_split={budget['eval_split']}`): episode "
         f"{', '.join(map(str, dataset['held_out_episodes']))} of episodes 0-{dataset['episodes'] - 1}, each of "
         "its frames scored on the same noise and timestep in every run."),
    ]
    if evaluation:
        lines.append(f"Evaluation: `lerobot-eval {' '.join(evaluation['flags'])}` on each candidate's chosen "
                     "checkpoint.")
    header = "| rank | candidate | updates | held-out loss |"
    rule = "|---:|---|---|---:|"
    if evaluation:
        header += " success % | mean return | success rank |"
        rule += "---:|---:|---:|"
    lines += ["", header, rule]
    for candidate in state["candidates"]:
        row = (f"| {candidate['rank']['validation']} | {candidate['name']} | {_updates(candidate['updates'])} "
               f"| {candidate['validation_loss']:.4f} |")
        if evaluation:
            result = candidate["evaluation"]
            row += f" {result['pc_success']:g} | {result['avg_sum_reward']:.1f} | {candidate['rank']['evaluation']} |"
        lines.append(row)
    lines += [
        "",
        ("Each candidate is its composed run's checkpoint of lowest held-out loss; updates are that checkpoint's. "
         "An FDP candidate's composed model had base + residual updates: its base (the base run's checkpoint of "
         "lowest held-out loss, trained on the prioritised group) and then its residual (on every modality, base "
         f"frozen), each run {budget['steps']} steps; a one-model candidate (DP-DiT) had only its own."),
    ]
    if state.get("agreement"):
        lines += ["", state["agreement"]["line"]]
    return "\n".join(lines) + "\n"


def _updates(updates: dict) -> str:
    """``1500 base + 1500 residual``, or ``1500`` for one model."""
    return " + ".join(str(count) if part == "joint" else f"{count} {part}" for part, count in updates.items())


def plot(state: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    candidates = state["candidates"]
    evaluated = state["evaluation"] is not None
    fig, axes = plt.subplots(1, 3 if evaluated else 2, figsize=(15 if evaluated else 11, 4.2),
                             gridspec_kw={"width_ratios": [2, 1, 1] if evaluated else [2, 1]})
    curves, colours = axes[0], plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for index, candidate in enumerate(candidates):
        colour = colours[index % len(colours)]
        offset = candidate["updates"].get("base", 0)
        steps, losses = zip(*candidate["validation_curve"], strict=True)
        steps = [offset + step for step in steps]
        if candidate["base_curve"]:  # the composed model starts as its base (zero-initialised residual)
            base = dict(candidate["base_curve"])
            curves.plot(*zip(*candidate["base_curve"], strict=True), "--", color=colour, alpha=0.6)
            steps, losses = [offset, *steps], [base[offset], *losses]
        curves.plot(steps, losses, "-o", ms=3, color=colour, label=candidate["name"])
        chosen = offset + candidate["updates"].get("residual", candidate["updates"].get("joint", 0))
        curves.plot(chosen, candidate["validation_loss"], "o", ms=10, mfc="none", color=colour)
    curves.set_xlabel("updates of the composed model (FDP: its base, dashed, then base + residual)")
    curves.set_ylabel("held-out denoising loss")
    curves.legend(fontsize=7)
    names = [c["name"] for c in candidates]
    losses = [c["validation_loss"] for c in candidates]
    bars = [(axes[1], losses, [f"{loss:.4f}" for loss in losses], "held-out loss (lower is better)")]
    if evaluated:
        results = [c["evaluation"] for c in candidates]
        bars.append((axes[2], [r["pc_success"] for r in results],
                     [f"{r['pc_success']:g}% (return {r['avg_sum_reward']:.1f})" for r in results],
                     "success % (higher is better)"))
    for axis, values, labels, title in bars:
        axis.barh(range(len(names)), values, color=[colours[i % len(colours)] for i in range(len(names))])
        for position, (value, label) in enumerate(zip(values, labels, strict=True)):
            axis.annotate(label, (value, position), xytext=(3, 0), textcoords="offset points", va="center", fontsize=7)
        axis.set_xlim(0, 1.25 * max(values) if max(values) > 0 else 1)
        axis.set_yticks(range(len(names)), names if axis is axes[1] else [""] * len(names), fontsize=7)
        axis.invert_yaxis()  # best held-out loss on top
        axis.set_title(title, fontsize=9)
    fig.suptitle(f"Priority search on {state['dataset']['repo_id']}: {state['budget']['steps']} steps per network",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
