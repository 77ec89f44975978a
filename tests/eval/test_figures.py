"""Figures write real PNGs of sensible size."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

from eval import figures as F
from eval.scoring import score_files
from eval.stats import threshold_sweep
from scenes.errors import DataFormatError


def _check_png(path: Path, min_w: int = 200, min_h: int = 150) -> None:
    assert path.is_file() and path.stat().st_size > 5_000
    img = mpimg.imread(path)
    assert img.shape[1] >= min_w and img.shape[0] >= min_h and img.std() > 0.01


@pytest.fixture()
def per_query(dataset: tuple[Path, Path]) -> pd.DataFrame:
    refs, preds = dataset
    return score_files([preds], refs).per_query


def _drawn(monkeypatch: pytest.MonkeyPatch) -> list:
    """The figures plot_* hand to the PNG writer (still written), to look at what they draw."""
    figs = []
    save = F._save

    def keep(fig, out, dpi):  # type: ignore[no-untyped-def]
        figs.append(fig)
        return save(fig, out, dpi)

    monkeypatch.setattr(F, "_save", keep)
    return figs


def test_paths_figure_with_samples_and_ellipses(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The frame, each method's path, the reference, the executed track, start and target, every
    sample, and one chi-square-95% ellipse per waypoint with the axes of a hand-made spread:
    waypoint 1 spreads +-2 px in x (var 16/3), waypoint 2 +-3 px in y (var 12), the ends not."""
    from matplotlib.patches import Ellipse

    figs = _drawn(monkeypatch)
    rng = np.random.default_rng(0)
    image = (rng.uniform(0, 255, (120, 200, 3))).astype(np.uint8)
    ref = np.column_stack([np.linspace(10, 190, 4), np.linspace(100, 20, 4)])
    off = np.zeros((4, 4, 2))
    off[:, 1, 0] = [-2.0, 2.0, -2.0, 2.0]
    off[:, 2, 1] = [-3.0, 3.0, -3.0, 3.0]
    samples = ref[None] + off
    methods = {"qwen": samples[0], "astar": ref + 3}
    out = F.plot_paths(tmp_path / "p.png", image=image, methods=methods,
                       reference=ref, executed=ref - 2, samples=samples, title="q")
    _check_png(out)
    (fig,) = figs
    (ax,) = fig.axes
    assert ax.get_title() == "q"
    (im,) = ax.images
    np.testing.assert_array_equal(im.get_array(), image)
    lines = {ln.get_label(): ln for ln in ax.lines if not ln.get_label().startswith("_")}
    assert set(lines) == {"samples", "reference", "executed", "qwen", "astar", "start", "target"}
    for label, xy in (("reference", ref), ("executed", ref - 2), *methods.items()):
        np.testing.assert_allclose(np.asarray(lines[label].get_xydata()), xy, err_msg=label)
    np.testing.assert_allclose(np.asarray(lines["start"].get_xydata()), ref[:1])
    np.testing.assert_allclose(np.asarray(lines["target"].get_xydata()), ref[-1:])
    drawn = [np.asarray(ln.get_xydata()) for ln in ax.lines if ln.get_color() == "orange"]
    assert len(drawn) == 4
    for k in range(4):
        np.testing.assert_allclose(drawn[k], samples[k])
    legend = {t.get_text() for t in ax.get_legend().get_texts()}
    assert legend == set(lines)
    ellipses = [p for p in ax.patches if isinstance(p, Ellipse)]
    assert len(ellipses) == 4
    chi2 = -2.0 * np.log(0.05)
    major = [0.0, 2 * np.sqrt(chi2 * 16 / 3), 2 * np.sqrt(chi2 * 12), 0.0]
    for i, e in enumerate(ellipses):
        np.testing.assert_allclose(e.center, ref[i], atol=1e-9)
        assert e.width == pytest.approx(major[i], abs=1e-9) and e.height == pytest.approx(0.0, abs=1e-9)
    assert ellipses[1].angle % 180 == pytest.approx(0.0, abs=1e-6)   # along x
    assert ellipses[2].angle % 180 == pytest.approx(90.0, abs=1e-6)  # along y
    F.plot_paths(tmp_path / "q.png", image=image, methods=methods, samples=samples, ellipses=False)
    assert not [p for p in figs[1].axes[0].patches if isinstance(p, Ellipse)]  # off: samples only
    assert len([ln for ln in figs[1].axes[0].lines if ln.get_color() == "orange"]) == 4


def test_ellipse_axes_follow_chi2_covariance() -> None:
    s = np.zeros((4, 1, 2))
    s[:, 0, 0] = [-1.0, 1.0, -1.0, 1.0]  # var_x = 4/3, var_y = 0
    (centre, w, h, _), = F.uncertainty_ellipses(s)
    assert w == pytest.approx(2 * np.sqrt(F.CHI2_2_95 * 4 / 3)) and h == pytest.approx(0.0)
    np.testing.assert_allclose(centre, [0, 0])


def test_dispersion_umax_and_sweep_figures(tmp_path: Path, per_query: pd.DataFrame) -> None:
    out, caption = F.plot_dispersion_by_error_quintile(per_query, tmp_path / "d.png", method="udav",
                                                       dispersion="dispersion_px")
    _check_png(out)
    assert "Spearman ρ" in caption and "D1" in caption and "D2" in caption
    u = per_query[per_query.method == "udav"].u_max
    out, caption = F.plot_umax_distribution({"all": u}, 0.45, tmp_path / "u.png")
    _check_png(out)
    assert f"{int((u > 0.45).sum())} of {len(u)}" in caption and "τ = 0.45" in caption
    sweep = threshold_sweep(per_query, "udav", "good", [0.2, 0.5, 0.8, 1.2])
    _check_png(F.plot_threshold_sweep(sweep, tmp_path / "s.png", chosen_tau=0.5))
    with pytest.raises(DataFormatError, match="finite"):
        F.plot_umax_distribution(u, float("nan"), tmp_path / "x.png")
