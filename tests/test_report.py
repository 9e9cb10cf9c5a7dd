"""The evaluate report's figures: colour scales, readable labels, and a method that answered
nothing drawn as such (``—``, not ``nan``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

import alvimg.report as report
from alvimg.cli import cli


def _luminance(rgb) -> float:
    c = np.asarray(rgb, float)[:3]
    c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(c @ [0.2126, 0.7152, 0.0722])


def _contrast(a, b) -> float:
    la, lb = sorted((_luminance(a), _luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


@pytest.mark.parametrize("cmap", ["magma_r", "viridis", "cividis"])
def test_cell_labels_take_the_colour_of_higher_contrast(cmap):
    from matplotlib import colormaps

    black, white = (0, 0, 0), (1, 1, 1)
    for rgba in colormaps[cmap](np.linspace(0, 1, 101)):
        chosen = report.readable_on(rgba)
        best = "k" if _contrast(rgba, black) >= _contrast(rgba, white) else "w"
        assert chosen == best, (cmap, rgba)
        assert _contrast(rgba, black if chosen == "k" else white) >= 4.5  # WCAG AA


def test_error_scale_separates_small_errors_and_marks_the_over_range():
    from matplotlib.colors import to_rgba

    cmap, norm = report.error_colours()
    # Half the scale goes to errors below ~7.5 deg (a square-root scale over 0-30 deg).
    assert float(norm(7.5)) == pytest.approx(0.5)
    assert float(norm(5.0)) - float(norm(2.0)) > 0.1
    over = to_rgba(report.ERROR_OVER)
    assert cmap(norm(31.0)) == pytest.approx(over) and cmap(norm(179.0)) == pytest.approx(over)
    assert cmap(norm(29.0)) != pytest.approx(over)
    # Light-ordered (readable in grey): luminance rises with the error up to the scale's top.
    lum = [_luminance(cmap(norm(e))) for e in np.linspace(0, 30, 31)]
    assert np.all(np.diff(lum) > 0)
    # Every in-range colour stands out on the white background (unlike viridis' last yellow).
    assert max(lum) < 0.75


def _abstaining(pairs):
    from alvimg.homing import HomingResult

    p = len(pairs)
    return HomingResult.from_home_frame(
        np.zeros((p, 3)), np.zeros(p), np.zeros(p), answered=np.zeros(p, bool)
    )


def test_a_method_that_answers_nothing_prints_and_draws_a_dash(office, tmp_path, monkeypatch):
    import alvimg.homing as homing

    monkeypatch.setitem(homing.METHODS, "hiss", _abstaining)
    texts = {}
    save = report._save

    def reading_save(fig, path):
        texts[path.name] = [t.get_text() for t in fig.findobj(lambda o: hasattr(o, "get_text"))]
        return save(fig, path)

    monkeypatch.setattr(report, "_save", reading_save)
    draw = report._draw_figures
    monkeypatch.setattr(report, "_draw_figures", lambda figures, workers: draw(figures, 1))
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["evaluate", str(office), "-o", str(out), "-j", "1"])
    assert result.exit_code == 0, result.output
    row = next(line for line in result.output.splitlines() if line[1:].startswith("hiss "))
    # AAE and median over no answered pair; AAE90 counts every abstention as 90 deg.
    assert row.split()[1:4] == ["—", "90.0°", "—"] and "nan" not in row, row
    assert json.loads((out / "metrics.json").read_text())["methods"]["hiss"]["coverage"] == 0
    # Every figure but the camera-body one (drawn only where camera-riding content was found).
    assert set(texts) == {f"{k}.png" for k in report.FIGURES if k != "camera_body"}
    for name, strings in texts.items():
        assert not any("nan" in s for s in strings), (name, strings)
    assert any("hiss: AAE here —" in s for s in texts["vector_fields.png"])
    assert any("hiss (AAE —, coverage 0.00)" in s for s in texts["error_cumulative.png"])
    assert "nan" not in (out / "report.md").read_text()
