"""``scripts/draw_method_figure.py`` draws the README's method figure: a PNG of the expected size."""

from __future__ import annotations

import importlib.util
import struct
from pathlib import Path

SCRIPT = Path(__file__).parents[1] / "scripts" / "draw_method_figure.py"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def load_script():
    spec = importlib.util.spec_from_file_location("draw_method_figure", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_SIGNATURE and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def test_the_method_figure_script_writes_a_png_of_the_expected_size(tmp_path):
    output = tmp_path / "figures" / "fdp-method.png"
    assert load_script().draw(output, svg=False) == [output]
    assert output.stat().st_size > 50_000  # a drawing, not an empty canvas
    assert png_size(output) == (1800, 1080)  # 9 x 5.4 inches at 200 dpi: ~900 px wide in a README, sharp
    assert not output.with_suffix(".svg").exists()
