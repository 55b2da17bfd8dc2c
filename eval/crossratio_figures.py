"""Figures of the cross-ratio report: histograms per set, sensitivity, spacing, truth errors.

Each function draws one PNG into the report's folder (written under a
temporary name, then renamed) and returns its file name for the Markdown.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.crossratio_study import SETS, TRUE_CR, StudyResult
from mocap.files import atomic_path

__all__ = ["histograms", "sensitivity_figure", "spacing_figure", "truth_figure"]


def _save(fig, path: Path) -> None:
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})


def _figure(w=7.0, h=4.2):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.13, top=0.92, wspace=0.35)
    FigureCanvasAgg(fig)
    return fig


# ---------------------------------------------------------------------- figures
def histograms(res: StudyResult, out: Path) -> list[str]:
    """One histogram of the cross-ratio per set, estimators overlaid; the files' names."""
    names = []
    ests = res.params["estimators"]
    for name in SETS:
        d = res.images[(res.images["set"] == name) & res.images["found"] & res.images["correct"]]
        if d.empty:
            continue
        fig = _figure()
        ax = fig.add_subplot()
        v = d["cross_ratio"].to_numpy()
        lo, hi = np.percentile(v, [0.5, 99.5])
        lo, hi = min(lo, TRUE_CR), max(hi, TRUE_CR)
        bins = np.linspace(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo), 40)
        for k, est in enumerate(ests):
            e = d[d["estimator"] == est]["cross_ratio"].to_numpy()
            if len(e):
                ax.hist(e, bins=bins, histtype="step", lw=1.4, color=f"C{k % 10}",
                        ls="-" if k < 10 else "--", label=f"{est} (n={len(e)})")
        ax.axvline(TRUE_CR, color="k", lw=1, ls=":", label="4/3")
        ref = res.reference[res.reference["set"] == name]["cr_light"].mean()
        if name.endswith("_taped"):
            ax.axvline(ref, color="grey", lw=1, ls="--", label="noise-free light centroid")
        ax.set_xlabel("image cross-ratio")
        ax.set_ylabel("images")
        ax.set_title(f"set {name}: cross-ratio per estimator")
        ax.legend(fontsize=7, ncols=2)
        fn = f"hist_{name}.png"
        _save(fig, out / fn)
        names.append(fn)
    return names


def sensitivity_figure(res: StudyResult, out: Path) -> str:
    """The cross-ratio's std against the image positions' std, at 3 m and 6 m."""
    fig = _figure(7.5, 4.2)
    ax = fig.add_subplot()
    s = res.summary
    for k, (d, c) in enumerate(sorted(res.curves.items())):
        pos = c.sigma_px > 0
        ax.plot(c.sigma_px[pos], c.cr_std[pos], "-", color=f"C{k}", label=f"Monte-Carlo, bar at "
                f"{d:g} m (span {c.span_px:.0f} px)")
        ax.plot(c.sigma_px[pos], c.slope * c.sigma_px[pos], ":", color=f"C{k}", lw=1)
        b = s[(s["set"] == f"{d:g}m") & s["std"].notna()]
        ax.plot(b["gt_rms_px"], b["std"], "o", color=f"C{k}", mfc="none",
                label=f"estimators at {d:g} m: truth RMS vs CR std")
    ax.set_xlabel("position std per coordinate (px)")
    ax.set_ylabel("cross-ratio std")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title("Cross-ratio spread against marker position noise (study camera)")
    ax.legend(fontsize=8)
    _save(fig, out / "sensitivity.png")
    return "sensitivity.png"


def spacing_figure(res: StudyResult, out: Path) -> str:
    """The spacing study: sensitivity of the cross-ratio over the inner markers' positions."""
    sp = res.spacing
    fig = _figure(10.0, 3.8)
    fig.subplots_adjust(left=0.07, right=0.95, wspace=0.55)
    for k, (key, title) in enumerate((("abs_std", "|grad CR|"), ("rel_std", "|grad CR| / CR"),
                                      ("rel_excess_std", "|grad CR| / (CR - 1)"))):
        ax = fig.add_subplot(1, 3, k + 1)
        ua, ub = np.unique(sp.a), np.unique(sp.b)
        grid = np.full((len(ub), len(ua)), np.nan)
        grid[np.searchsorted(ub, sp.b), np.searchsorted(ua, sp.a)] = np.log10(getattr(sp, key))
        im = ax.pcolormesh(ua, ub, grid, cmap="viridis", shading="nearest")
        fig.colorbar(im, ax=ax, label="log10", shrink=0.8)
        ax.plot([1 / 3], [2 / 3], "r+", ms=10, label="equal")
        a, b, _ = sp.best[key]
        ax.plot([a], [b], "wx", ms=8, mec="k", label="least")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("a (2nd marker)")
        if k == 0:
            ax.set_ylabel("b (3rd marker)")
            ax.legend(fontsize=7, loc="lower right")
    _save(fig, out / "spacing.png")
    return "spacing.png"


def truth_figure(res: StudyResult, out: Path) -> str:
    """Position error against the truth per estimator and set, beside the bound."""
    fig = _figure(8.0, 4.0)
    ax = fig.add_subplot()
    ests = res.params["estimators"]
    s = res.summary.set_index(["set", "estimator"])
    w = 0.8 / len(SETS)
    x = np.arange(len(ests))
    for k, name in enumerate(SETS):
        vals = [s.loc[(name, e), "gt_rms_bare_px"] if (name, e) in s.index else np.nan for e in ests]
        ax.bar(x + (k - 1.5) * w, vals, w, color=f"C{k}", label=f"{name} (bare markers)")
        if name in res.crb_summary.index:
            ax.hlines(res.crb_summary.loc[name, "sigma_bare_px"], -0.5, len(ests) - 0.5,
                      color=f"C{k}", ls=":", lw=1)
    ax.set_yscale("log")
    ax.set_xticks(x, ests, rotation=30, ha="right", fontsize=8)
    fig.subplots_adjust(bottom=0.22)
    ax.set_ylabel("RMS error per coordinate (px)")
    ax.set_title("Error against the projected centre; dotted: Cramér-Rao bound")
    ax.legend(fontsize=7)
    _save(fig, out / "truth_error.png")
    return "truth_error.png"


# ---------------------------------------------------------------------- text
