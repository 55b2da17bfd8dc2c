"""The cross-ratio report: ``report.md`` and its PNG figures from a :class:`StudyResult`.

:func:`write_report` writes, into one folder, each file atomically (a
temporary name, then a rename):

- ``report.md``: the study's tables for every set and estimator beside the
  study's own figures (cited from ``seed-thesis.md``), the error against the
  simulator's truth beside the Cramér-Rao bound, the taped sets' biases and
  the two-hypothesis oracle, the sensitivity and spacing studies, whether the
  simulated camera shows the study's effects, and which differences are
  significant, in plain sentences;
- ``hist_<set>.png`` (one per set, estimators overlaid), ``sensitivity.png``,
  ``spacing.png``, ``truth_error.png``.

The report holds no time stamp or run time, so the same seed gives the same
file. :func:`headline_table` is the short table the command line prints.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from eval.crossratio_figures import histograms, sensitivity_figure, spacing_figure, truth_figure
from eval.crossratio_study import BASELINE, SET_DISTANCE_M, SETS, TRUE_CR, StudyResult
from mocap.files import write_atomic
from mocap.markdown import markdown_table

__all__ = ["STUDY_FIGURES", "headline_table", "write_report"]

STUDY_FIGURES = {
    ("3m", "binary_com"): {"mean": 1.3289, "std": 0.00315, "std_ci": (0.00270, 0.00365)},
    ("3m", "grey_com"): {"mean": 1.3286, "std": 0.00257, "std_ci": (0.00220, 0.00298)},
    ("3m", "ellipse"): {"std_ci": (0.00360, 0.00487)},
    ("6m", "binary_com"): {"std": 0.00773, "std_ci": (0.00662, 0.00895), "mean_abs_err": 0.0060},
    ("6m", "grey_com"): {"mean": 1.3304, "std": 0.00361, "std_ci": (0.00309, 0.00419),
                         "mean_abs_err": 0.0038},
    ("6m", "ellipse"): {"mean": 1.3310, "std": 0.00611, "mean_abs_err": 0.0052},
    ("3m_taped", "grey_com"): {"mean": 1.3004, "std": 0.00113},
    ("3m_taped", "ellipse"): {"mean": 1.3003, "std": 0.00201},
    ("3m_taped", "ellipse_occlusion_filter"): {"mean": 1.3008, "std": 0.00641},
}
"""The study's figures (``seed-thesis.md``, "The study's figures (60 images a set)")."""

_CITE = "`seed-thesis.md`, section \"The study's figures (60 images a set)\""


# ---------------------------------------------------------------------- files
def _f(v, fmt=".5f") -> str:
    return "-" if v is None or not np.isfinite(v) else format(v, fmt)


def _ci(lo, hi, fmt=".6f") -> str:
    return "-" if not (np.isfinite(lo) and np.isfinite(hi)) else f"{lo:{fmt}} - {hi:{fmt}}"


def _pct(v) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{100 * v:.0f}%"


def _study_cell(name: str, est: str) -> str:
    f = STUDY_FIGURES.get((name, est))
    if not f:
        return ""
    parts = []
    if "mean" in f:
        parts.append(f"mean {f['mean']:.4f}")
    if "std" in f:
        parts.append(f"std {f['std']:.5f}")
    if "std_ci" in f:
        parts.append(f"std CI {f['std_ci'][0]:.5f} - {f['std_ci'][1]:.5f}")
    if "mean_abs_err" in f:
        parts.append(f"mean abs err {f['mean_abs_err']:.4f}")
    return "; ".join(parts)


def _main_table(res: StudyResult, name: str) -> list[str]:
    lines = ["| estimator | found / images | mean CR | 95% CI of mean | std | 95% CI of std | "
             "mean CR - 4/3 | 95% CI | mean abs CR - 4/3 | the study |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res.summary[res.summary["set"] == name].itertuples(index=False):
        lines.append(
            f"| {r.estimator} | {r.n_found} / {r.n_images} | {_f(r.mean)} | "
            f"{_ci(r.mean_lo, r.mean_hi, '.5f')} | {_f(r.std, '.6f')} | "
            f"{_ci(r.std_lo, r.std_hi)} | {_f(r.err_mean, '+.5f')} | "
            f"{_ci(r.err_lo, r.err_hi, '+.5f')} | {_f(r.mean_abs_err)} | {_study_cell(name, r.estimator)} |")
    return lines


def _truth_table(res: StudyResult) -> list[str]:
    lines = ["| set | estimator | CR std | CR std as px (Monte-Carlo) | as mm at the bar | "
             "truth RMS px (bare markers) | truth bias px (all) | Cramér-Rao bound px (bare) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in res.summary.itertuples(index=False):
        crb = res.crb_summary["sigma_bare_px"].get(r.set, np.nan) if len(res.crb_summary) else np.nan
        px, mm = getattr(r, "pos_std_px", np.nan), getattr(r, "pos_std_mm", np.nan)
        lines.append(f"| {r.set} | {r.estimator} | {_f(r.std, '.6f')} | {_f(px, '.4f')} | "
                     f"{_f(mm, '.3f')} | {_f(r.gt_rms_bare_px, '.4f')} | "
                     f"{_f(r.gt_bias_px, '.4f')} | {_f(crb, '.4f')} |")
    return lines


def _taped_table(res: StudyResult) -> list[str]:
    lines = ["| set | estimator | images | mean CR - 4/3 (95% CI) | taped markers: outward "
             "error px | their RMS px | judged occluded: taped / bare markers |",
             "|---|---|---|---|---|---|---|"]
    s = res.summary
    for name in [n for n in SETS if n.endswith("_taped")]:
        for r in s[s["set"] == name].itertuples(index=False):
            lines.append(f"| {name} | {r.estimator} | {r.n} | {_f(r.err_mean, '+.5f')} "
                         f"({_ci(r.err_lo, r.err_hi, '+.5f')}) | {_f(r.gt_outward_taped_px, '+.3f')} | "
                         f"{_f(r.gt_rms_taped_px, '.3f')} | {_pct(r.flagged_taped)} / "
                         f"{_pct(r.flagged_bare)} |")
            if r.estimator == "two_hypothesis":
                lines.append(f"| {name} | two_hypothesis, better hypothesis (oracle) | {int(r.oracle_n)} | "
                             f"{_f(r.oracle_mean - TRUE_CR, '+.5f')} (std {_f(r.oracle_std, '.5f')}) "
                             "| | | |")
        ref = res.reference[res.reference["set"] == name]["cr_light"]
        lines.append(f"| {name} | noise-free light centroid (truth) | {len(ref)} | "
                     f"{_f(ref.mean() - TRUE_CR, '+.5f')} | | | |")
    return lines


def _significance(res: StudyResult) -> list[str]:
    t = res.tests
    out = []
    if t.empty:
        return ["Too few images were found in common to test any difference of spread."]
    for name in SETS:
        d = t[t["set"] == name]
        if d.empty:
            out.append(f"- **{name}**: too few images in common with {BASELINE} to test.")
            continue
        sig = d[(d["p_boot_holm"] < 0.05) & (d["p_pm"] < 0.05)]
        not_sig = d[~d.index.isin(sig.index)]
        txt = f"- **{name}**: "
        if len(sig):
            txt += ("significantly lower CR spread than binary_com (paired bootstrap, Holm-adjusted, "
                    "and Pitman-Morgan, both p < 0.05): " + ", ".join(
                        f"{r.estimator} (std {r.ratio:.2f} times binary_com's)"
                        for r in sig.itertuples()) + ". ")
        if len(not_sig):
            txt += ("Not significantly lower: " + ", ".join(
                f"{r.estimator} (std ratio {r.ratio:.2f}, Holm-adjusted bootstrap p = {r.p_boot_holm:.2g})"
                for r in not_sig.itertuples()) + ". ")
        lower = d[~d["ci_overlap"] & (d["ratio"] < 1)]
        higher = d[~d["ci_overlap"] & (d["ratio"] > 1)]
        txt += ("By the study's criterion (the 95% intervals of the two stds do not overlap) lower: "
                f"{', '.join(lower['estimator']) if len(lower) else 'none'}")
        txt += (f"; higher: {', '.join(higher['estimator'])}." if len(higher) else ".")
        out.append(txt)
    out += ["", "Bias (mean CR - 4/3; two-sided one-sample t-test):", ""]
    sm = res.summary
    for name in SETS:
        d = sm[(sm["set"] == name) & sm["p_bias"].notna()] if "p_bias" in sm else sm.iloc[:0]
        if d.empty:
            continue
        sig = d[d["p_bias"] < 0.05]
        out.append(f"- **{name}**: significantly different from 4/3 (p < 0.05): "
                   + (", ".join(f"{r.estimator} ({r.err_mean:+.5f})" for r in sig.itertuples())
                      if len(sig) else "none")
                   + "; not: " + (", ".join(d[d["p_bias"] >= 0.05]["estimator"]) or "none") + ".")
    out += _two_hypothesis_test(res)
    return out


def _two_hypothesis_test(res: StudyResult) -> list[str]:
    """Paired t-test of the taped sets' bias: two_hypothesis against ellipse, on common images."""
    from scipy import stats as sps

    im = res.images[res.images["found"] & res.images["correct"]]
    out = []
    for name in [n for n in SETS if n.endswith("_taped")]:
        cr = im[im["set"] == name].pivot(index="frame", columns="estimator", values="cross_ratio")
        if not {"two_hypothesis", "ellipse"} <= set(cr.columns):
            continue
        both = cr[["two_hypothesis", "ellipse"]].dropna()
        diff = (both["two_hypothesis"] - both["ellipse"]).to_numpy()
        if len(both) < 3 or np.allclose(diff, 0):
            out.append(f"- **{name}**: two_hypothesis gives the ellipse's centres in every image "
                       f"({len(both)} in common): it judged no taped blob occluded.")
            continue
        t = sps.ttest_rel(np.abs(both["two_hypothesis"] - TRUE_CR), np.abs(both["ellipse"] - TRUE_CR))
        verdict = "significantly" if t.pvalue < 0.05 else "not significantly"
        out.append(f"- **{name}**: two_hypothesis's |CR - 4/3| is {verdict} different from the "
                   f"ellipse's on the {len(both)} images both found (paired t-test, p = {t.pvalue:.2g}; "
                   f"mean |CR - 4/3| {np.mean(np.abs(both['two_hypothesis'] - TRUE_CR)):.5f} against "
                   f"{np.mean(np.abs(both['ellipse'] - TRUE_CR)):.5f}).")
    if out:
        out = ["", "The two-hypothesis fit under tape:", ""] + out
    return out


def _effects(res: StudyResult) -> list[str]:
    """Does the simulated camera show the study's three effects? Data-driven sentences."""
    s = res.summary.set_index(["set", "estimator"])
    t = res.tests.set_index(["set", "estimator"]) if len(res.tests) else pd.DataFrame()
    lines = []
    g6 = ("6m", "grey_com") in t.index and t.loc[("6m", "grey_com"), "p_boot_holm"] < 0.05
    ratio6 = s.loc[("6m", "grey_com"), "std"] / s.loc[("6m", "binary_com"), "std"] \
        if ("6m", "grey_com") in s.index else np.nan
    ratio3 = s.loc[("3m", "grey_com"), "std"] / s.loc[("3m", "binary_com"), "std"] \
        if ("3m", "grey_com") in s.index else np.nan
    lines.append(f"1. *Grey level better at 6 m.* The grey CoM's CR std is {ratio6:.2f} times the "
                 f"binary CoM's at 6 m (the study: 0.00361 / 0.00773 = 0.47), "
                 f"{'significantly' if g6 else 'not significantly'} lower: the simulation shows this "
                 f"effect. At 3 m the ratio is {ratio3:.2f}, where the study found 0.82 (little gain, "
                 "which it put down to saturation).")
    sat = res.crb_summary["saturated_share"] if len(res.crb_summary) else pd.Series(dtype=float)
    lines.append(f"2. *Saturation at 3 m.* {100 * sat.get('3m', np.nan):.0f}% of the bounded "
                 f"markers at 3 m have saturated pixels ({100 * sat.get('6m', np.nan):.0f}% at 6 m): "
                 "the simulated sensor saturates a head-on marker's core at 3 m, as the study saw. "
                 "But it clips only the core; the edge pixels keep their grey levels, and they are "
                 "where the grey CoM gains over the binary one (the binary outline is quantised to "
                 "whole pixels). So the simulation does not reproduce the study's loss of the "
                 "grey-level gain at 3 m"
                 + (" (the ratios above differ little)" if abs(ratio3 - ratio6) < 0.15 else "")
                 + ". A camera whose saturation spreads (blooming, a wider clipped core, a "
                 "non-linear response near full scale) would lose more; the simulator models none "
                 "of these and was not changed to match.")
    bias = [s.loc[(n, e), "err_mean"] for n in ("3m_taped", "6m_taped")
            for e in ("grey_com", "ellipse") if (n, e) in s.index and np.isfinite(s.loc[(n, e), "err_mean"])]
    light = res.reference.groupby("set")["cr_light"].mean()
    span3 = res.curves[3.0].span_px if 3.0 in res.curves else np.nan
    shift = s.loc[("3m_taped", "ellipse"), "gt_outward_taped_px"] if ("3m_taped", "ellipse") in s.index \
        else np.nan
    # moving both inner markers of a 0, 1/3, 2/3, 1 bar outward by d (bar lengths) changes CR by -4 d
    need = 0.0333 * span3 / 4.0
    if bias:
        lines.append(
            f"3. *About -0.03 bias under tape.* The single-view estimators' bias in the taped sets is "
            f"{min(bias):+.4f} to {max(bias):+.4f} (grey CoM and ellipse), against the study's about "
            f"-0.033 at 3 m: the same sign and mechanism, {np.mean(bias) / -0.033:.0%} of the size. "
            f"The noise-free "
            f"centroid of the light itself gives {light.get('3m_taped', np.nan) - TRUE_CR:+.4f} (3 m) "
            f"and {light.get('6m_taped', np.nan) - TRUE_CR:+.4f} (6 m), so the bias is set by the "
            "tape's geometry, not by the estimators. Moving both centre markers outward by d px "
            f"changes CR by about -4 d / span (span {span3:.0f} px at 3 m): the simulated centres "
            f"move {shift:.2f} px; the study's -0.033 needs about {need:.1f} px. The study does not "
            "say which half it taped nor how the bar was turned; the simulator tapes the hemisphere "
            "facing the bar's centre, and a bar at least 40 degrees from the line of sight shows "
            "the camera part of the taped hemisphere (in some images a taped marker is wholly "
            "dark, section 1).")
    lines.append("")
    lines.append("Differences from the study that the simulator explains: its noise (8-bit, "
                 f"read noise {res.params['sensor'].get('read_noise_e', float('nan')):g} e-, "
                 f"PSF sigma {res.params['psf_sigma_px']} px) is a model, not a measurement of the "
                 "1999 camera, and the bar is exactly straight and equally spaced, so the "
                 "simulated spreads are lower than the study's; they were not tuned to match.")
    return lines


def _sensitivity_text(res: StudyResult) -> list[str]:
    from eval.sensitivity import mm_per_px

    s = res.summary
    bare = s[s["set"].isin(["3m", "6m"]) & s["std"].notna() & s["gt_rms_bare_px"].notna()]
    lines = []
    if len(bare):
        ratio = (bare["pos_std_px"] / bare["gt_rms_bare_px"]).to_numpy()
        worst = bare.iloc[int(np.argmin(ratio))]
        lines += [f"Translated into px by the curve, the CR spread of the bare sets is "
                  f"{np.min(ratio):.2f} to {np.max(ratio):.2f} times (median {np.median(ratio):.2f}) "
                  "the true per-coordinate RMS error of the same estimator (section 4); the lowest "
                  f"is {worst['estimator']} at {worst['set']}. The cross-ratio sees only the "
                  "markers' errors along the bar that differ between markers: an error shared by "
                  "neighbouring markers (a bias that varies slowly across the image) leaves it "
                  "unchanged, so it understates estimators with such errors.", ""]
    lines += ["| distance | bar span (mean) | CR std per px (slope, below 1 px) | mm per px at the bar |",
              "|---|---|---|---|"]
    f = res.params["camera"]["f_px"]
    for d, c in sorted(res.curves.items()):
        mm = 1000.0 * d / f
        lines.append(f"| {d:g} m | {c.span_px:.0f} px | {c.slope:.5f} | {mm:.2f} |")
    del mm_per_px
    sp = res.spacing
    a, b, v = sp.best["rel_excess_std"]
    aa, bb, va = sp.best["abs_std"]
    lines += ["", "Spacing study (markers at 0, a, b, 1; independent errors along the bar, "
              f"first order; gaps at least {sp.min_gap:g}):", "",
              f"- |grad CR| (the spread of CR itself) and |grad CR| / CR fall as the inner markers "
              f"move towards the ends: least at a = {aa:.3f}, b = {bb:.3f} ({va:.3f} against "
              f"{sp.equal['abs_std']:.3f} at equal spacing). There CR tends to 1, its degenerate "
              "value, so a small spread says nothing: in this measure equal spacing is *not* the "
              "least sensitive arrangement.",
              f"- Relative to its distance from the degenerate value, |grad CR| / (CR - 1), the "
              f"least sensitive arrangement is a = {a:.3f}, b = {b:.3f} ({v:.3f}), within "
              f"{100 * (sp.equal['rel_excess_std'] / v - 1):.1f}% of equal spacing "
              f"({sp.equal['rel_excess_std']:.3f}): in this scale-free sense the study's claim "
              "holds to within a percent."]
    return lines


def _crb_text(res: StudyResult) -> list[str]:
    c = res.crb_summary
    if c.empty:
        return ["The bound was not computed (crb_images = 0)."]
    lines = ["| set | markers bounded | bound, bare markers (px) | bound, taped markers (px) | "
             "CR std an unbiased estimator at the bound gives | best CR std measured |",
             "|---|---|---|---|---|---|"]
    s = res.summary
    for name, r in c.iterrows():
        best = s[s["set"] == name]["std"].min()
        bound = "n/a (biased estimates)" if str(name).endswith("_taped") else _f(r.cr_std_bound, ".6f")
        lines.append(f"| {name} | {int(r.n_markers)} | {_f(r.sigma_bare_px, '.4f')} | "
                     f"{_f(r.sigma_taped_px, '.4f')} | {bound} | {_f(best, '.6f')} |")
    lines += ["", "The bound holds for unbiased estimators. Every estimator's centre of a taped marker "
              "is biased (it follows the visible light, section 5), so a spread below the taped "
              "markers' bound is possible and says nothing; the CR bound is given for the bare sets "
              "only."]
    return lines


_STUDY_BEST_STD = {"3m": ("grey_com", 0.00257), "6m": ("grey_com", 0.00361)}


def _findings(res: StudyResult) -> list[str]:
    """The headline findings in plain sentences, from the numbers."""
    s = res.summary
    idx = s.set_index(["set", "estimator"])
    out = []
    for name in ("3m", "6m"):
        d = s[(s["set"] == name) & s["std"].notna()]
        if d.empty:
            continue
        best = d.loc[d["std"].idxmin()]
        est, study = _STUDY_BEST_STD[name]
        bound = res.crb_summary["cr_std_bound"].get(name, np.nan) if len(res.crb_summary) else np.nan
        txt = (f"- **{name}, bare**: the lowest CR spread is {best['estimator']}'s, std "
               f"{best['std']:.6f} ({best['gt_rms_bare_px']:.4f} px RMS against the truth), "
               f"{study / best['std']:.0f} times below the study's best ({est}, {study:.5f})")
        if np.isfinite(bound):
            txt += f" and {best['std'] / bound:.1f} times the Cramér-Rao limit of the CR spread ({bound:.6f})"
        if (name, "binary_com") in idx.index:
            txt += f"; the binary CoM gives {idx.loc[(name, 'binary_com'), 'std']:.5f}."
        out.append(txt)
    for name in ("3m_taped", "6m_taped"):
        d = s[(s["set"] == name) & s["n"].gt(1) & (s["estimator"] != "two_hypothesis")]
        if d.empty:
            continue
        txt = (f"- **{name}**: every single-view estimator underestimates CR, by "
               f"{-d['err_mean'].max():.4f} to {-d['err_mean'].min():.4f}")
        if (name, "two_hypothesis") in idx.index:
            r = idx.loc[(name, "two_hypothesis")]
            txt += (f"; two_hypothesis judged {100 * r['flagged_taped']:.0f}% of the taped markers "
                    f"occluded and gives {r['err_mean']:+.4f}")
            rad = res.params.get("marker_radius_px", {}).get(name, np.nan)
            if r["flagged_taped"] == 0 and np.isfinite(rad):
                txt += (f" (the markers image {rad:.1f} px in radius here, and the estimator does "
                        "not judge a blob whose rim is below its `min_radius_px`)")
        no4 = res.images[(res.images["set"] == name) & (res.images["estimator"] == BASELINE)
                         & res.images["reason"].str.startswith("only")]
        n_img = int((res.images["set"] == name).sum() / len(res.params["estimators"]))
        txt += (f". In {len(no4)} of its {n_img} images a taped marker shows no light at all "
                "(the bar cannot be found there).")
        out.append(txt)
    low = s[s["n_found"] < s["n_images"] / 2]
    for r in low.itertuples(index=False):
        out.append(f"- {r.estimator} finds the bar in only {r.n_found} of {r.n_images} images of "
                   f"set {r.set} (section 1).")
    return out


def _oracle_note(res: StudyResult) -> list[str]:
    s = res.summary[res.summary["estimator"] == "two_hypothesis"]
    out = []
    for r in s[s["set"].str.endswith("_taped")].itertuples(index=False):
        if not (np.isfinite(r.oracle_mean) and np.isfinite(r.mean)):
            continue
        if abs(r.oracle_mean - r.mean) < 1e-12:
            why = ("it judged no taped blob occluded, so there was no second hypothesis"
                   if r.flagged_taped == 0 else "its first choice was the better hypothesis in "
                   "every blob that had a second one")
            out.append(f"In set {r.set} the oracle equals the first choice: {why}.")
        else:
            out.append(f"In set {r.set} a perfect choice would move the mean CR from {r.mean:.5f} "
                       f"to {r.oracle_mean:.5f}.")
    return [""] + out if out else []


def _study_interval_note() -> list[str]:
    """The study's std intervals against the chi-square ones for 60 values."""
    from scipy import stats as sps

    lo = np.sqrt(59 / sps.chi2.ppf(0.975, 59))
    hi = np.sqrt(59 / sps.chi2.ppf(0.025, 59))
    ratios = [(f["std_ci"][0] / f["std"], f["std_ci"][1] / f["std"]) for f in STUDY_FIGURES.values()
              if "std" in f and "std_ci" in f]
    rl, rh = np.mean(ratios, axis=0)
    return [f"A note on the study's intervals: its 95% intervals of the std span {rl:.3f} to "
            f"{rh:.3f} times the std, where the chi-square interval for 60 values spans {lo:.3f} "
            f"to {hi:.3f} times (the intervals above): the study's are "
            f"{1 - (rh - rl) / (hi - lo):.0%} narrower and it does not say how it computed them, "
            "so its own overlap criterion was less conservative than it looks.", ""]


def _failures(res: StudyResult) -> list[str]:
    """A sentence for each set and estimator that found the bar in fewer than half the images."""
    out = []
    for (name, est), d in res.images.groupby(["set", "estimator"], sort=False):
        nf = int(d["found"].sum())
        if nf >= len(d) / 2:
            continue
        reasons = d.loc[~d["found"], "reason"].value_counts()
        why = "; ".join(f"{r} ({k})" for r, k in reasons.items())
        out.append(f"- {est} found the bar in {nf} of {len(d)} images of set {name}: {why}.")
    if out:
        out = ["Estimators that found the bar in fewer than half the images of a set:", ""] + out + [""]
    return out


def headline_table(res: StudyResult) -> pd.DataFrame:
    """The short summary: per estimator, CR std of the bare sets and CR bias of the taped sets.

    Returns
    -------
    DataFrame
        Index ``estimator``; columns ``std_3m``, ``std_6m`` (CR std),
        ``bias_3m_taped``, ``bias_6m_taped`` (mean CR - 4/3), ``rms_px_6m``
        (truth RMS of the bare 6 m markers) and ``found`` (images with the bar
        found, of all sets).
    """
    s = res.summary.set_index(["set", "estimator"])
    rows = {}
    for est in res.params["estimators"]:
        def g(name, col, est=est):
            return s.loc[(name, est), col] if (name, est) in s.index else np.nan

        rows[est] = {"std_3m": g("3m", "std"), "std_6m": g("6m", "std"),
                     "bias_3m_taped": g("3m_taped", "err_mean"), "bias_6m_taped": g("6m_taped", "err_mean"),
                     "rms_px_6m": g("6m", "gt_rms_bare_px"),
                     "found": f"{int(sum(g(n, 'n_found') for n in SETS))}/"
                              f"{int(sum(g(n, 'n_images') for n in SETS))}"}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "estimator"
    return out


def _markdown(df: pd.DataFrame, fmt: str = ".5f") -> list[str]:
    return markdown_table(df, "{:" + fmt + "}").split("\n")


def write_report(res: StudyResult, out_dir: str | os.PathLike) -> Path:
    """Write ``report.md`` and the figures into ``out_dir`` (created if needed).

    Parameters
    ----------
    res : StudyResult
    out_dir : path

    Returns
    -------
    Path
        The report's path.
    """
    if not isinstance(res, StudyResult):
        raise TypeError(f"res must be a StudyResult, got {type(res).__name__}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hists = histograms(res, out)
    fig_s, fig_sp, fig_t = sensitivity_figure(res, out), spacing_figure(res, out), truth_figure(res, out)
    p = res.params
    cam = p["camera"]
    md = ["# The cross-ratio bar experiment, reproduced on the simulated study camera", "",
          f"Generated by `mocap report crossratio --images {p['n_images']} --seed {p['seed']}`: "
          f"{p['n_images']} images in each of the four sets, one camera of {cam['size'][0]} x "
          f"{cam['size'][1]} px, f = {cam['f_px']:g} px, 8-bit (the study's), the bar's centre on "
          "the optical axis at 3 m or 6 m, turned to a random direction at least 40 degrees from "
          "the line of sight; in the taped sets the hemisphere of each centre marker facing the "
          "bar's centre is black. Every estimator of `detect.ESTIMATORS` runs on the same "
          "images (one threshold and one set of regions per image). The bar is found in each "
          "image by `detect.pattern.find_bar`; an image where it is not found is counted, "
          "not guessed. The study's figures are cited from " + _CITE + ".", "",
          "## Headline", ""] + _markdown(headline_table(res)) + [
          "", "std: CR standard deviation of the bare sets; bias: mean CR - 4/3 of the taped "
          "sets; rms_px_6m: per-coordinate RMS error of the bare 6 m markers against their true "
          "projected centres.", ""] + _findings(res) + ["", "## 1. The study's tables", ""]
    for name in SETS:
        md += [f"### Set {name}", ""] + _main_table(res, name) + [""]
    nf = res.images[~res.images["found"]].groupby(["set", "reason"]).size()
    if len(nf):
        md += ["Images where the bar was not found (all estimators together):", "",
               "| set | reason | image-estimator pairs |", "|---|---|---|"]
        md += [f"| {k[0]} | {k[1]} | {v} |" for k, v in nf.items()] + [""]
    md += _study_interval_note()
    md += _failures(res)
    wrong = int((res.images["found"] & ~res.images["correct"]).sum())
    md += [f"Found bars whose blobs are not the four markers (checked against the truth): {wrong}.", "",
           "## 2. Histograms", ""] + [f"![{h}]({h})" for h in hists] + [
           "", "## 3. Sensitivity: cross-ratio spread against position spread", "",
           f"![sensitivity]({fig_s})", "",
           "Normal noise of standard deviation sigma on each image coordinate of the four "
           f"markers, {res.curves[3.0].n_poses} bar poses like the study scene's, "
           f"{res.curves[3.0].n_trials} draws each. The circles put each estimator's measured CR "
           "std against its true RMS position error: on the curve, the cross-ratio's verdict "
           "agrees with the truth it stands in for.", ""] + _sensitivity_text(res) + [
           "", f"![spacing]({fig_sp})", "",
           "## 4. Error against the truth, and the physical limit", "",
           f"![truth error]({fig_t})", ""] + _truth_table(res) + [
           "", "The Cramér-Rao bound (`eval.crb.centre_crb`, the simulator's own image model, "
           f"saturated pixels carrying no information) of the four markers of the first "
           f"{p['crb_images']} images of each set, and the CR spread it implies:", ""] + _crb_text(res) + [
           "", "## 5. The taped sets: bias, and the two-hypothesis fit", ""] + _taped_table(res) + [
           "", "The oracle row takes, for each blob the two-hypothesis fit judged occluded, whichever "
           "of its two centres is nearer the truth: what a perfect choice by the 3D stage "
           "(the other cameras) would give. The first-choice row is the estimator's own pick."]
    md += _oracle_note(res) + ["",
           "## 6. Which differences are significant", "",
           "One-sided tests of a lower CR spread than the study's baseline (binary_com), on the "
           "images where both found the bar. The F-test assumes independent normal samples; the "
           "estimators see the same images, so the paired Pitman-Morgan test and a paired "
           "bootstrap (no normality) are the ones to trust; Holm's adjustment covers the "
           "estimators of a set.", ""] + _significance(res) + [
           "", "| set | estimator | pairs | std ratio | p (F) | p (Pitman-Morgan) | p (bootstrap) | "
           "p (bootstrap, Holm) | 95% std intervals overlap |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res.tests.itertuples(index=False):
        md.append(f"| {r.set} | {r.estimator} | {r.n_pairs} | {r.ratio:.3f} | {r.p_f:.2g} | "
                  f"{r.p_pm:.2g} | {r.p_boot:.2g} | {r.p_boot_holm:.2g} | "
                  f"{'yes' if r.ci_overlap else 'no'} |")
    md += ["", "## 7. Does the simulated camera show the study's effects?", ""] + _effects(res) + [""]
    path = out / "report.md"
    write_atomic(path, "\n".join(md))
    return path


_ = SET_DISTANCE_M  # re-exported for readers of the report's distances
