"""Draw the README's picture of FDP's block-wise composition: ``docs/figures/fdp-method.png`` (and .svg).

What it shows follows the code:

- the base DiT ``eps_theta(x_t, y^{1:k}, t)`` (``lerobot_fdp/nn/conditional_dit.py``, ``dit.py``):
  its tokens are the H noisy actions; the prioritised inputs (e.g. proprioception) are encoded
  (MLP per vector, ResNet-18 per camera) into a vector that, with the step, drives every block's
  AdaLN;
- the residual ViT ``eps_phi(x_t, y^{1:M}, t)`` (``lerobot_fdp/nn/blockwise_residual.py``): its
  tokens are one per input and observation step, over all inputs (a linear map per vector, a
  patch embedding whose patch is the whole image per camera); the noisy actions and the step drive
  its AdaLN;
- after each residual block, a zero-initialised layer (``zero_module``; a 1x1 conv from the S
  observation tokens to the H action tokens by default) whose output is added to the matching
  base block's output, so that an untrained residual leaves the base unchanged;
- phase 2 trains the residual (and its zero layers) with ``||eps - eps_theta - eps_phi||^2`` over
  the frozen base; sampling runs DDIM on ``eps_theta + eps_phi``.

Deterministic: the same matplotlib gives the same bytes. Only matplotlib's own DejaVu fonts.

    .venv/bin/python scripts/draw_method_figure.py                 # docs/figures/fdp-method.{png,svg}
    .venv/bin/python scripts/draw_method_figure.py --output /tmp/fdp.png --no-svg
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Circle, FancyBboxPatch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUTPUT = ROOT / "docs" / "figures" / "fdp-method.png"
WIDTH, HEIGHT = 100.0, 60.0  # drawing units; one unit is 0.09 inch
INCH_PER_UNIT = 0.09
DPI = 200  # 1800 x 1080 px, shown at ~900 px in a README

TRAINED = {"face": "#fde4c8", "edge": "#c2620a"}  # the residual: trained in phase 2
FROZEN = {"face": "#dbe6f3", "edge": "#3a6595"}  # the base: frozen in phase 2
ZERO = {"face": "#eeeeee", "edge": "#555555"}  # zero-initialised layers (trained with the residual)
INPUT = {"face": "#ffffff", "edge": "#444444"}
NOTE = {"face": "#f7f7f7", "edge": "#999999"}
ARROW = "#333333"
ZERO_ARROW = "#c2620a"


def box(ax, x0, y0, x1, y1, text, style, size=9.5, dashed=False, weight="normal", rotation=0, lw=1.3):
    ax.add_patch(
        FancyBboxPatch(
            (x0, y0), x1 - x0, y1 - y0, boxstyle="round,pad=0,rounding_size=0.8",
            facecolor=style["face"], edgecolor=style["edge"], linewidth=lw, linestyle="--" if dashed else "-",
        )
    )
    if text:
        ax.text((x0 + x1) / 2, (y0 + y1) / 2, text, ha="center", va="center", fontsize=size, weight=weight,
                rotation=rotation, linespacing=1.35)


def arrow(ax, start, end, color=ARROW, lw=1.2, style="-|>", connection="arc3"):
    ax.annotate("", xy=end, xytext=start, arrowprops={"arrowstyle": style, "color": color, "lw": lw,
                "shrinkA": 0, "shrinkB": 0, "mutation_scale": 11, "connectionstyle": connection})


STYLE = {"font.family": "DejaVu Sans", "mathtext.fontset": "dejavusans", "svg.hashsalt": "fdp-method"}


def draw(output: Path, svg: bool = True) -> list[Path]:
    """Write the figure to ``output`` (a PNG) and, with ``svg``, beside it as an SVG; the paths written."""
    with plt.rc_context(STYLE):
        return _draw(output, svg)


def _draw(output: Path, svg: bool) -> list[Path]:
    fig = plt.figure(figsize=(WIDTH * INCH_PER_UNIT, HEIGHT * INCH_PER_UNIT), dpi=DPI)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, WIDTH)
    ax.set_ylim(0, HEIGHT)
    ax.axis("off")

    res_x0, res_x1 = 5.5, 29.0  # residual ViT column
    zero_x0, zero_x1 = 31.8, 41.8  # zero layers
    base_x0, base_x1 = 44.5, 66.5  # base DiT column
    res_c, base_c = (res_x0 + res_x1) / 2, (base_x0 + base_x1) / 2
    res_cond_x, base_cond_x = 3.0, 69.3  # AdaLN conditioning rails
    panel_x0, panel_x1 = 73.0, 99.5

    # Column titles.
    ax.text(res_c, 57.6, r"residual ViT  $\epsilon_\phi(x_t,\, y^{1:M},\, t)$", ha="center", va="center",
            fontsize=11, weight="bold", color=TRAINED["edge"])
    ax.text(res_c, 55.2, "all inputs; trained in phase 2", ha="center", va="center", fontsize=9,
            color=TRAINED["edge"])
    ax.text(base_c + 1.5, 57.6, r"base DiT  $\epsilon_\theta(x_t,\, y^{1:k},\, t)$", ha="center", va="center",
            fontsize=11, weight="bold", color=FROZEN["edge"])
    ax.text(base_c + 1.5, 55.2, "prioritised inputs (e.g. proprioception); frozen in phase 2", ha="center",
            va="center", fontsize=9, color=FROZEN["edge"])

    # Inputs (the noisy actions and the step feed both networks; drawn once per network).
    box(ax, 0.5, 1.0, 7.8, 6.6, "$x_t$, $t$", INPUT, size=9.5)
    box(ax, 9.0, 1.0, 31.5, 6.6, "$y^{1:M}$: all inputs\nproprioception + 2 cameras", INPUT, size=9)
    box(ax, 41.0, 1.0, 59.5, 6.6, "$x_t$: noisy action chunk\n(H x A), at step $t$", INPUT, size=9)
    box(ax, 60.5, 1.0, 72.0, 6.6, "$y^{1:k}$, $t$\nprioritised", INPUT, size=9)

    # Embeddings.
    tokens_y0, tokens_y1 = 9.6, 16.2
    box(ax, res_x0, tokens_y0, res_x1, tokens_y1,
        "S = T x M observation tokens:\nlinear (state), whole-image\npatch embedding (camera)", TRAINED, size=8.8)
    box(ax, base_x0, tokens_y0, base_x1, tokens_y1, "H action tokens\nlinear($x_t$) + position", FROZEN, size=9)
    arrow(ax, (res_c, 6.6), (res_c, tokens_y0))  # y^{1:M} -> observation tokens
    arrow(ax, (50.25, 6.6), (50.25, tokens_y0))  # x_t -> action tokens

    # Blocks 1, 2 and N, each followed on the base by the block-wise sum (a circle of radius r).
    r = 1.1
    block_ys = [(18.8, 23.2), (28.4, 32.8), (40.2, 44.6)]
    plus_ys = [top + 1.3 + r for _, top in block_ys]
    final_y0, final_y1 = plus_ys[-1] + r + 1.8, plus_ys[-1] + r + 5.1

    # AdaLN conditioning rails: the residual's on (t, x_t), the base's on (t, y^{1:k}) (blocks and final layer).
    centres = [(y0 + y1) / 2 for y0, y1 in block_ys]
    rails = (
        (res_cond_x, TRAINED["edge"], res_x0, centres),
        (base_cond_x, FROZEN["edge"], base_x1, centres + [final_y0 + 1.0]),
    )
    for x, color, edge, targets in rails:
        ax.plot([x, x], [6.6, targets[-1]], color=color, lw=1.6, solid_capstyle="butt")
        for y in targets:
            arrow(ax, (x, y), (edge, y), color=color, lw=1.0)
    ax.text(res_cond_x - 1.6, 28.0, r"AdaLN: emb($t$) + linear($x_t$)", rotation=90, ha="center", va="center",
            fontsize=8.5, color=TRAINED["edge"])
    ax.text(base_cond_x + 1.7, 28.0, r"AdaLN: emb($t$) + W $\cdot$ MLP($y^{1:k}$)", rotation=90, ha="center",
            va="center", fontsize=8.5, color=FROZEN["edge"])

    # Blocks, zero layers and the block-wise sums.
    labels = ["1", "2", "N = 12"]
    for (y0, y1), plus_y, label in zip(block_ys, plus_ys, labels, strict=True):
        box(ax, res_x0, y0, res_x1, y1, f"ViT block {label}\nattention + MLP", TRAINED, size=9)
        box(ax, base_x0, y0, base_x1, y1, f"DiT block {label}\nattention + MLP", FROZEN, size=9)
        box(ax, zero_x0, plus_y - 3.7, zero_x1, plus_y + 1.2, "zero layer\n(init 0)", ZERO, size=8.5, dashed=True)
        arrow(ax, (res_x1, plus_y - 3.0), (zero_x0, plus_y - 3.0), color=ZERO_ARROW)
        ax.add_patch(Circle((base_c, plus_y), r, facecolor="white", edgecolor=ARROW, lw=1.2, zorder=3))
        ax.text(base_c, plus_y - 0.05, "+", ha="center", va="center", fontsize=11, zorder=4)
        arrow(ax, (zero_x1, plus_y), (base_c - r, plus_y), color=ZERO_ARROW)
        arrow(ax, (base_c, y1), (base_c, plus_y - r))
    for c, below in ((res_c, block_ys[1][1]), (base_c, plus_ys[1] + r)):  # blocks 3 .. N-1: a dotted line
        arrow(ax, (c, tokens_y1), (c, block_ys[0][0]))
        ax.plot([c, c], [below + 0.4, block_ys[2][0] - 0.4], color=ARROW, lw=1.6, linestyle=(0, (1, 2.2)))
    arrow(ax, (res_c, block_ys[0][1]), (res_c, block_ys[1][0]))
    arrow(ax, (base_c, plus_ys[0] + r), (base_c, block_ys[1][0]))
    ax.text(res_c + 1.0, 36.5, "blocks 3 .. N-1", ha="left", va="center", fontsize=8, color="#666666")
    ax.text(base_c + 1.0, 38.4, "blocks 3 .. N-1", ha="left", va="center", fontsize=8, color="#666666")

    # Final layer and the composed prediction.
    box(ax, base_x0, final_y0, base_x1, final_y1, "final layer (AdaLN + linear)", FROZEN, size=9)
    arrow(ax, (base_c, plus_ys[2] + r), (base_c, final_y0))
    box(ax, panel_x0, 49.2, panel_x1, 54.0, r"$\epsilon_\theta + \epsilon_\phi$  (H x A)", NOTE, size=12,
        weight="bold")
    arrow(ax, (base_x1, final_y1 - 1.0), (panel_x0, final_y1 - 1.0))

    # What each phase trains, and sampling.
    notes = [
        (41.4, 47.0, "phase 1 (base)",
         r"train $\epsilon_\theta$ alone: $\|\epsilon - \epsilon_\theta\|^2$"),
        (27.6, 39.8, "phase 2 (residual)",
         ("base frozen; train the ViT and the\nzero layers:  "
         r"$\|\epsilon - \epsilon_\theta - \epsilon_\phi\|^2$" "\n"
         r"zero layers start at 0, so $\epsilon_\phi = 0$:" "\nthe model starts as the base")),
        (19.5, 25.9, "sampling", r"DDIM (8 steps) on $\epsilon_\theta + \epsilon_\phi$"),
    ]
    for y0, y1, title, text in notes:
        box(ax, panel_x0, y0, panel_x1, y1, "", NOTE)
        ax.text(panel_x0 + 1.2, y1 - 1.3, title, ha="left", va="center", fontsize=9.5, weight="bold")
        ax.text(panel_x0 + 1.2, y1 - 2.6, text, ha="left", va="top", fontsize=8.8, linespacing=1.45)
    arrow(ax, ((panel_x0 + panel_x1) / 2, 49.2), ((panel_x0 + panel_x1) / 2, 47.0))

    # Legend.
    legend = [(TRAINED, False, "trained in phase 2"), (FROZEN, False, "frozen in phase 2"),
              (ZERO, True, "zero-initialised (trained)")]
    for index, (style, dashed, text) in enumerate(legend):
        y = 16.6 - 3.4 * index
        box(ax, panel_x0 + 0.5, y - 1.0, panel_x0 + 3.5, y + 1.0, "", style, dashed=dashed)
        ax.text(panel_x0 + 4.6, y, text, ha="left", va="center", fontsize=9)
    ax.text(panel_x0 + 0.5, 6.0, "one zero layer per block: a 1x1 conv\nmapping the S observation tokens\n"
            "to the H action tokens (default)", ha="left", va="top", fontsize=8.3, color="#444444",
            linespacing=1.35)

    output.parent.mkdir(parents=True, exist_ok=True)
    written = [output]
    fig.savefig(output, dpi=DPI, metadata={"Software": None})
    if svg:
        written.append(output.with_suffix(".svg"))
        fig.savefig(written[-1], metadata={"Date": None, "Creator": None})
    plt.close(fig)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="the PNG (the SVG goes beside it)")
    parser.add_argument("--no-svg", action="store_true", help="write the PNG only")
    args = parser.parse_args()
    for path in draw(args.output, svg=not args.no_svg):
        print(path)


if __name__ == "__main__":
    main()
