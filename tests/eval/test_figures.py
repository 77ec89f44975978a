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


def test_paths_figure_with_samples_and_ellipses(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    image = (rng.uniform(0, 255, (120, 200, 3))).astype(np.uint8)
    ref = np.column_stack([np.linspace(10, 190, 16), np.linspace(100, 20, 16)])
    samples = ref[None] + rng.normal(0, 4, (5, 16, 2))
    out = F.plot_paths(tmp_path / "p.png", image=image, methods={"qwen": samples[0], "astar": ref + 3},
                       reference=ref, executed=ref - 2, samples=samples, title="q")
    _check_png(out)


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
