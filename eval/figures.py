"""The paper's figures as PNGs (matplotlib, Agg backend: headless).

- :func:`plot_paths`: paths over the UAV frame (reference, executed track, each
  method, start/target, optional K samples and chi-square-95% ellipses per waypoint).
- :func:`plot_dispersion_by_error_quintile`: fig. error_plot_box.
- :func:`plot_umax_distribution`: fig. tau-choice (tau is a parameter, taken from the
  run's config by the caller; nothing here has a default tau).
- :func:`plot_threshold_sweep`: mean/P90/P95 error and reconsideration % against tau.
- :func:`plot_error_vs_reconsideration`: mean error against the reconsidered share, one
  line per UDAV sweep, the medoid baseline at 0 % and a bootstrap band (the sweep of the
  paper's Table main_planner_comparison drawn as a trade-off curve).

All coordinates are Image 1 pixels (x right, y down); images are drawn with
``extent`` so pixel centres sit at integer coordinates.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402
from numpy.typing import ArrayLike, NDArray  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from eval.stats import error_quintiles, group_spearman  # noqa: E402
from scenes.errors import DataFormatError  # noqa: E402
from scenes.io import atomic_write_bytes  # noqa: E402

CHI2_2_95 = float(chi2.ppf(0.95, df=2))
"""chi^2_{2, 0.95} of Eq. normalized_uncertainty (about 5.991)."""


def _save(fig: plt.Figure, out: str | Path, dpi: int) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())


def uncertainty_ellipses(samples: ArrayLike) -> list[tuple[NDArray[np.float64], float, float, float]]:
    """Per-waypoint chi-square-95% ellipses of K samples.

    Args:
        samples: (K, N, 2) waypoints (resampled to a common N), pixels, K >= 2.

    Returns:
        N tuples (centre (2,), width px, height px, angle deg): full axes
        ``2 * sqrt(chi2_{2,0.95} * lambda)`` of the sample covariance (ddof=1), the
        same covariance as Eq. normalized_uncertainty.
    """
    s = np.asarray(samples, dtype=np.float64)
    if s.ndim != 3 or s.shape[2] != 2 or s.shape[0] < 2:
        raise DataFormatError(f"samples must be (K >= 2, N, 2), got {s.shape}.")
    out = []
    for i in range(s.shape[1]):
        cov = np.cov(s[:, i, :].T, ddof=1)
        vals, vecs = np.linalg.eigh(cov)
        vals = np.clip(vals, 0.0, None)
        angle = float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1])))
        out.append((s[:, i, :].mean(axis=0), float(2 * np.sqrt(CHI2_2_95 * vals[1])),
                    float(2 * np.sqrt(CHI2_2_95 * vals[0])), angle))
    return out


def plot_paths(out: str | Path, *, image: ArrayLike | None = None,
               methods: Mapping[str, ArrayLike] | None = None, reference: ArrayLike | None = None,
               executed: ArrayLike | None = None, start: ArrayLike | None = None,
               target: ArrayLike | None = None, samples: ArrayLike | None = None,
               ellipses: bool = True, title: str = "", image_size: tuple[int, int] | None = None,
               dpi: int = 120, ends: bool = False) -> Path:
    """Draw paths over the UAV frame.

    Args:
        out: PNG path.
        image: (H, W, 3) uint8 RGB frame, or None (white canvas of ``image_size`` (W, H)).
        methods: label -> (N, 2) path, pixels.
        reference, executed: (L, 2) reference PathGuide / executed UGV track, pixels.
        start, target: (2,) pixels; default the reference's endpoints.
        samples: (K, N, 2) stochastic samples of one method, drawn thin, with per-waypoint
            chi-square-95% ellipses when ``ellipses``.
        ends: mark where each method's path ends (a driven track: where the UGV stopped).
    """
    fig, ax = plt.subplots(figsize=(8, 5))
    if image is not None:
        img = np.asarray(image)
        h, w = img.shape[:2]
        ax.imshow(img, extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    else:
        if image_size is None:
            pts = [np.asarray(p) for p in [*(methods or {}).values(), reference, executed] if p is not None]
            if not pts:
                raise DataFormatError("plot_paths needs an image, image_size or at least one path.")
            allp = np.vstack(pts)
            w, h = int(allp[:, 0].max() * 1.1 + 10), int(allp[:, 1].max() * 1.1 + 10)
        else:
            w, h = image_size
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
    if samples is not None:
        s = np.asarray(samples, dtype=np.float64)
        for k in range(s.shape[0]):
            ax.plot(s[k, :, 0], s[k, :, 1], color="orange", lw=0.8, alpha=0.6,
                    label="samples" if k == 0 else None)
        if ellipses and s.shape[0] >= 2:
            for centre, ew, eh, ang in uncertainty_ellipses(s):
                ax.add_patch(Ellipse(tuple(centre), ew, eh, angle=ang, fill=False, color="orange", lw=0.8))
    if reference is not None:
        r = np.asarray(reference)
        ax.plot(r[:, 0], r[:, 1], "-", color="lime", lw=2.5, label="reference")
    if executed is not None:
        e = np.asarray(executed)
        ax.plot(e[:, 0], e[:, 1], "--", color="white", lw=2.0, label="executed")
    colors = plt.get_cmap("tab10")
    for i, (label, xy) in enumerate((methods or {}).items()):
        p = np.asarray(xy)
        ax.plot(p[:, 0], p[:, 1], "-o", ms=2.5, lw=1.6, color=colors(i % 10), label=label)
        if ends:
            ax.plot(*p[-1], marker="X", ms=8, color=colors(i % 10), mec="black", ls="none")
    if start is None and reference is not None:
        start = np.asarray(reference)[0]
    if target is None and reference is not None:
        target = np.asarray(reference)[-1]
    if start is not None:
        ax.plot(*np.asarray(start), marker="o", ms=9, color="blue", mec="white", ls="none", label="start")
    if target is not None:
        ax.plot(*np.asarray(target), marker="*", ms=14, color="red", mec="white", ls="none", label="target")
    ax.set_title(title)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.legend(loc="best", fontsize=7, framealpha=0.7)
    return _save(fig, out, dpi)


def plot_dispersion_by_error_quintile(per_query: pd.DataFrame, out: str | Path, *, error: str = "ade",
                                      dispersion: str = "u_max", method: str | None = None,
                                      by: str = "dataset", dpi: int = 120) -> tuple[Path, str]:
    """Box plot of ``dispersion`` per error quintile, one panel per ``by`` group (fig. error_plot_box).

    Returns:
        (PNG path, caption) -- the caption states Spearman rho (and p) per group, also
        drawn under the figure.
    """
    df = per_query if method is None else per_query[per_query["method"] == method]
    if df.empty:
        raise DataFormatError(f"no rows for method {method!r}.")
    q = error_quintiles(df, error=error, dispersion=dispersion, by=by)
    rho = group_spearman(q, dispersion, error, by=by)
    groups = sorted(q[by].astype(str).unique())
    fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups), 3.8), squeeze=False)
    for ax, g in zip(axes[0], groups, strict=True):
        sub = q[q[by].astype(str) == g]
        data = [sub.loc[sub["error_group"] == k, dispersion].to_numpy(dtype=float) for k in range(1, 6)]
        ax.boxplot(data, tick_labels=[f"Q{k}" for k in range(1, 6)])
        r = rho[g]
        ax.set_title(f"{g}: Spearman ρ = {r.rho:.3f} (p = {r.p:.2g}, n = {r.n})", fontsize=9)
        ax.set_xlabel(f"{error} quintile (Q1 lowest)")
        ax.set_ylabel(dispersion)
    caption = ("Dispersion by trajectory-error quintile; " +
               "; ".join(f"Spearman ρ = {rho[g].rho:.3f} on {g} (p = {rho[g].p:.2g})" for g in groups) + ".")
    fig.text(0.5, -0.04, caption, ha="center", fontsize=8, wrap=True)
    return _save(fig, out, dpi), caption


def plot_umax_distribution(u_max: ArrayLike | Mapping[str, ArrayLike], tau: float, out: str | Path, *,
                           bins: int = 30, dpi: int = 120) -> tuple[Path, str]:
    """Histogram of u_max (one series per group when a mapping) with the threshold at ``tau``.

    ``tau`` is the run's configured threshold: the caller reads it from the config.
    Returns (PNG path, caption stating how many queries trigger reconsideration).
    """
    if not np.isfinite(tau):
        raise DataFormatError(f"tau must be finite, got {tau!r}.")
    series = dict(u_max) if isinstance(u_max, Mapping) else {"all": u_max}
    raw = {k: np.asarray(v, dtype=float) for k, v in series.items()}
    arrays = {k: v[np.isfinite(v)] for k, v in raw.items()}
    allv = np.concatenate(list(arrays.values())) if arrays else np.zeros(0)
    n_inf = int(sum(np.isinf(v).sum() for v in raw.values()))
    if len(allv) == 0:
        raise DataFormatError("no finite u_max values to plot.", fix="score predictions that carry u_max")
    fig, ax = plt.subplots(figsize=(6, 3.8))
    edges = np.histogram_bin_edges(allv, bins=bins).tolist()
    for label, v in arrays.items():
        ax.hist(v, bins=edges, alpha=0.6, label=f"{label} (n={len(v)})")
    ax.axvline(tau, color="k", ls="--", lw=1.5, label=f"τ = {tau:g}")
    n_trig, n_all = int((allv > tau).sum()) + n_inf, len(allv) + n_inf  # inf exceeds every tau
    inf_txt = f", {n_inf} with u_max = inf (not drawn) among them" if n_inf else ""
    caption = (f"Distribution of u_max; at τ = {tau:g}, {n_trig} of {n_all} queries "
               f"({100 * n_trig / n_all:.1f}%{inf_txt}) trigger reconsideration.")
    ax.set_xlabel("u_max (normalised, Eq. normalized_uncertainty)")
    ax.set_ylabel("queries")
    ax.legend(fontsize=8)
    ax.set_title(caption, fontsize=8)
    return _save(fig, out, dpi), caption


def plot_threshold_sweep(sweep: pd.DataFrame, out: str | Path, *, chosen_tau: float | None = None,
                         dpi: int = 120) -> Path:
    """Mean/P90/P95 error (left axis) and reconsideration % (right axis) against tau.

    Args:
        sweep: rows of :func:`eval.stats.threshold_sweep`.
        chosen_tau: the configured tau, marked with a vertical line.
    """
    needed = ("tau", "mean", "p90", "p95", "reconsider_pct")
    lacking = [c for c in needed if c not in sweep.columns]
    if lacking or sweep.empty:
        raise DataFormatError(f"sweep table lacks columns {lacking} or is empty.")
    s = sweep.sort_values("tau")
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for col, style in (("mean", "-o"), ("p90", "-s"), ("p95", "-^")):
        ax.plot(s["tau"], s[col], style, ms=4, label=col.upper() if col != "mean" else "mean")
    ax.set_xlabel("τ")
    ax.set_ylabel("ADE (px)")
    ax2 = ax.twinx()
    ax2.plot(s["tau"], s["reconsider_pct"], ":", color="gray", marker="x", label="reconsider %")
    ax2.set_ylabel("reconsideration (%)")
    if chosen_tau is not None:
        ax.axvline(chosen_tau, color="k", ls="--", lw=1)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="best")
    return _save(fig, out, dpi)


def plot_error_vs_reconsideration(sweeps: Mapping[str, pd.DataFrame], out: str | Path, *,
                                  baselines: Mapping[str, float] | None = None,
                                  chosen: Mapping[str, float] | None = None, metric: str = "ADE (px)",
                                  footer: str = "", dpi: int = 120) -> tuple[Path, str]:
    """Mean error against the share of reconsidered queries, one line per UDAV sweep.

    Args:
        sweeps: label -> rows of :func:`eval.stats.threshold_sweep` (``reconsider_pct``,
            ``mean``, ``tau``; with ``mean_ci_low``/``mean_ci_high`` a shaded bootstrap band).
            Each point is labelled with its tau; a flat sweep (all rows equal,
            :func:`eval.stats.is_flat_sweep`) says so in its legend entry.
        baselines: label -> mean error of the nominal medoid (no reconsideration), drawn at 0 %
            as a star with a dotted line across.
        chosen: label -> the tau the report uses, circled.
        footer: a line under the figure (the run's manifest summary).

    Returns:
        (PNG path, caption).
    """
    from eval.stats import is_flat_sweep

    if not sweeps or any(s.empty for s in sweeps.values()):
        raise DataFormatError("plot_error_vs_reconsideration needs at least one non-empty sweep.")
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    colors = plt.get_cmap("tab10")
    flat = []
    for i, (label, sweep) in enumerate(sweeps.items()):
        lacking = [c for c in ("tau", "mean", "reconsider_pct") if c not in sweep.columns]
        if lacking:
            raise DataFormatError(f"sweep {label!r} lacks columns {lacking}.")
        s = sweep.sort_values(["reconsider_pct", "tau"])
        col = colors(i % 10)
        is_flat = is_flat_sweep(sweep)
        flat += [label] if is_flat else []
        x, y = s["reconsider_pct"].to_numpy(float), s["mean"].to_numpy(float)
        if {"mean_ci_low", "mean_ci_high"} <= set(s.columns):
            ax.fill_between(x, s["mean_ci_low"].to_numpy(float), s["mean_ci_high"].to_numpy(float),
                            color=col, alpha=0.15, lw=0)
        ax.plot(x, y, "-o", ms=4, color=col, label=label + (" (flat sweep)" if is_flat else ""))
        for xi, yi, t in zip(x, y, s["tau"], strict=True):
            ax.annotate(f"{t:g}", (xi, yi), xytext=(3, 4), textcoords="offset points", fontsize=6, color=col)
        if chosen and label in chosen:
            hit = s[np.isclose(s["tau"].to_numpy(float), chosen[label])]
            if len(hit):
                ax.plot(hit["reconsider_pct"], hit["mean"], "o", ms=10, mfc="none", mec=col,
                        label=f"{label}: τ = {chosen[label]:g}")
        if baselines and label in baselines and np.isfinite(baselines[label]):
            ax.plot([0.0], [baselines[label]], "*", ms=12, color=col, mec="k", label=f"{label}: medoid (0 %)")
            ax.axhline(baselines[label], color=col, ls=":", lw=1)
    ax.set_xlim(-3, 103)
    ax.set_xlabel("reconsidered queries (%)")
    ax.set_ylabel(f"mean {metric}")
    ax.legend(fontsize=7, loc="best")
    caption = ("Mean error against the share of reconsidered queries (labels: τ; band: bootstrap 95 % CI "
               "of the mean; star: the medoid without reconsideration).")
    if flat:
        caption += " Flat sweep (" + ", ".join(flat) + "): every tau reconsiders the same queries."
    ax.set_title(caption, fontsize=7, wrap=True)
    if footer:
        fig.text(0.5, -0.03, footer, ha="center", fontsize=6, color="#555")
    return _save(fig, out, dpi), caption


def method_paths_from_predictions(predictions: Sequence[Any], query_id: str) -> dict[str, NDArray[np.float64]]:
    """method -> waypoints of the ok predictions for one query (records of scenes.records)."""
    out: dict[str, NDArray[np.float64]] = {}
    for p in predictions:
        rec = getattr(p, "record", p)
        if rec.query_id == query_id and rec.ok and rec.waypoints is not None:
            out[rec.method] = np.asarray(rec.waypoints)
    return out


def plot_clearance_paths(out: str | Path, field: object, methods: Mapping[str, ArrayLike], *,
                         image: ArrayLike | None = None, reference: ArrayLike | None = None,
                         step_px: float = 1.0, vmax: float | None = None, title: str = "",
                         dpi: int = 120) -> Path:
    """Each method's path coloured by clearance (px) over the frame, collisions marked.

    Args:
        field: an :class:`eval.traversability.FrameField` of the frame.
        methods: label -> (N, 2) path, pixels.
        image: (H, W, 3) uint8 frame; without it the lethal mask is drawn in grey.
        vmax: top of the colour scale (default: the largest finite clearance on the paths).
    """
    from matplotlib.collections import LineCollection
    from scipy.ndimage import map_coordinates

    from eval.metrics import densify_batch

    lethal = np.asarray(field.lethal)  # type: ignore[attr-defined]
    clearance = np.asarray(field.clearance_px)  # type: ignore[attr-defined]
    h, w = lethal.shape
    fig, ax = plt.subplots(figsize=(8, 5))
    extent = (-0.5, w - 0.5, h - 0.5, -0.5)
    if image is not None:
        ax.imshow(np.asarray(image), extent=extent)
        ax.imshow(np.ma.masked_where(~lethal, lethal), extent=extent, cmap="Reds", alpha=0.35, vmin=0, vmax=1)
    else:
        ax.imshow(lethal, extent=extent, cmap="Greys", vmin=0, vmax=1.5)
    if not methods:
        raise DataFormatError("plot_clearance_paths needs at least one path.")
    labels = list(methods)
    xy, owner, _, _ = densify_batch([np.asarray(methods[k], float) for k in labels], step_px)
    clear = map_coordinates(clearance, [np.clip(xy[:, 1], 0, h - 1), np.clip(xy[:, 0], 0, w - 1)],
                            order=1, mode="nearest")
    finite = clear[np.isfinite(clear)]
    top = vmax if vmax is not None else (float(finite.max()) if len(finite) else 1.0)
    norm = plt.Normalize(0.0, max(top, 1e-6))
    styles = ["-", "--", "-.", ":"]
    lc = None
    for i, label in enumerate(labels):
        sel = owner == i
        pts = xy[sel]
        c = np.where(np.isfinite(clear[sel]), clear[sel], top)
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        lc = LineCollection(list(segs), cmap="viridis", norm=norm, linewidths=3, linestyles=styles[i % 4])
        lc.set_array(0.5 * (c[:-1] + c[1:]))
        ax.add_collection(lc)
        rc = np.clip(np.rint(pts[:, ::-1]).astype(int), 0, [h - 1, w - 1])
        hit = lethal[rc[:, 0], rc[:, 1]]
        if hit.any():
            ax.plot(pts[hit, 0], pts[hit, 1], "x", color="red", ms=5, label=f"{label}: collision")
        anchor = pts[min(len(pts) - 1, int(len(pts) * (0.35 + 0.15 * (i % 4))))]  # labels apart
        ax.annotate(label, anchor, color="white", fontsize=8, xytext=(4, 4), textcoords="offset points",
                    bbox={"facecolor": "black", "alpha": 0.5, "pad": 1})
    if reference is not None:
        r = np.asarray(reference)
        ax.plot(r[:, 0], r[:, 1], color="white", lw=1, ls="--", label="reference")
    if lc is not None:
        fig.colorbar(lc, ax=ax, label="clearance to nearest lethal pixel (px)")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_title(title or f"clearance ({getattr(field, 'source', '')} mask)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    return _save(fig, out, dpi)
