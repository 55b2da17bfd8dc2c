"""The cross-ratio study and its report, generated at a small image count."""

import argparse

import numpy as np
import pytest

from eval.crossratio_study import SETS, TRUE_CR, StudyInputError, run_study
from eval.report_crossratio import headline_table, write_report

ESTS = ["binary_com", "grey_com", "ellipse", "two_hypothesis"]
SMALL = dict(estimators=ESTS, crb_images=1, n_resamples=199, mc_poses=30, mc_trials=10)


@pytest.fixture(scope="module")
def study():
    return run_study(n_images=6, seed=3, **SMALL)


def test_study_measures_against_the_truth(study):
    im, s = study.images, study.summary
    assert set(im["set"]) == set(SETS) and set(im["estimator"]) == set(ESTS)
    assert len(im) == 4 * 6 * len(ESTS)
    # the truth's own cross-ratio is the bar's, in every image (projective invariance)
    assert np.allclose(study.reference["cr_proj"], TRUE_CR, atol=1e-9)
    # every bar found is the true one, and the bare bar is found in (nearly) every image
    assert not (im["found"] & ~im["correct"]).any()
    bare = im[im["set"].isin(["3m", "6m"]) & (im["estimator"] != "ellipse_occlusion_filter")]
    assert bare["found"].mean() > 0.9
    # an image without the bar says why
    assert (im.loc[~im["found"], "reason"] != "").all()
    # summary numbers are those of the images
    r = s[(s["set"] == "6m") & (s["estimator"] == "grey_com")].iloc[0]
    v = im[(im["set"] == "6m") & (im["estimator"] == "grey_com") & im["found"]]["cross_ratio"]
    assert r["mean"] == pytest.approx(v.mean()) and r["std"] == pytest.approx(v.std(ddof=1))
    assert r["err_mean"] == pytest.approx(v.mean() - TRUE_CR)


def test_cross_ratio_verdict_agrees_with_the_truth(study):
    s = study.summary
    bare = s[s["set"].isin(["3m", "6m"]) & s["std"].notna()]
    # The CR spread, translated to px by the Monte-Carlo curve, is the true position error
    # within the sampling error of 6 images (the chi-square 95% range of a std from 6 values is
    # 0.62 to 2.45 times) and the CR's blindness to errors common to the markers (60-image
    # runs: 0.7 to 1.1 times).
    ratio = bare["pos_std_px"] / bare["gt_rms_bare_px"]
    assert ratio.between(0.3, 2.5).all(), bare[["set", "estimator", "pos_std_px", "gt_rms_bare_px"]]
    # Tape hides the inner half of the centre markers: their centres move outward along the
    # bar, and the cross-ratio falls below 4/3, as the study found.
    taped = s[s["set"].str.endswith("_taped") & s["n"].gt(1)]
    single = taped[taped["estimator"] != "two_hypothesis"]
    assert (single["gt_outward_taped_px"] > 0.1).all()
    assert (single["err_hi"] < 0).all()
    # the two-hypothesis fit takes the centre from the visible half's rim, at 3 m (big images)
    bias = taped.set_index(["set", "estimator"])["err_mean"]
    assert abs(bias["3m_taped", "two_hypothesis"]) < 0.5 * abs(bias["3m_taped", "ellipse"])
    light = study.reference.groupby("set")["cr_light"].mean()
    assert light["3m_taped"] < TRUE_CR - 0.005 and abs(light["3m"] - TRUE_CR) < 1e-3
    # the oracle of the two-hypothesis fit is never worse than its first choice, per image
    th = study.images[(study.images["estimator"] == "two_hypothesis") & study.images["found"]]
    assert (np.abs(th["cr_oracle"] - TRUE_CR) <= np.abs(th["cr_error"]) + 1e-12).all()


def test_bound_and_tests(study):
    c = study.crb_summary
    assert set(c.index) == set(SETS)
    assert (c["sigma_bare_px"] > 0).all()
    # the far bar images smaller and dimmer: a weaker bound
    assert c.loc["6m", "sigma_bare_px"] > c.loc["3m", "sigma_bare_px"]
    t = study.tests
    assert {"3m", "6m"} <= set(t["set"])  # the bare sets, where every image has the bar
    assert set(t["baseline"]) == {"binary_com"}
    assert t[["p_f", "p_pm", "p_boot", "p_boot_holm"]].apply(lambda v: v.between(0, 1)).all().all()
    assert (t["p_boot_holm"] >= t["p_boot"] - 1e-12).all()


def test_report_is_written_atomically_and_reproducibly(study, tmp_path):
    path = write_report(study, tmp_path / "a")
    text = path.read_text()
    for heading in ("## 1. The study's tables", "## 2. Histograms", "## 3. Sensitivity",
                    "## 4. Error against the truth", "## 5. The taped sets",
                    "## 6. Which differences are significant", "## 7. Does the simulated camera"):
        assert heading in text
    assert "seed-thesis.md" in text and "1.3289" in text  # the study's figures, cited
    for png in ["hist_3m.png", "sensitivity.png", "spacing.png", "truth_error.png"]:
        assert f"({png})" in text
        assert (path.parent / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(path.parent.glob(".*.tmp"))
    # the same seed gives the same numbers (the bound is left out to save time: it does not
    # enter the other tables)
    again = run_study(n_images=6, seed=3, **dict(SMALL, crb_images=0))
    for name in ("images", "summary", "tests", "reference"):
        a, b = getattr(study, name), getattr(again, name)
        assert a.equals(b), name
    h = headline_table(study)
    assert list(h.index) == ESTS and h.loc["binary_com", "std_6m"] > 0


def test_command_line(tmp_path, capsys):
    from studio.cmd_report import register

    p = argparse.ArgumentParser(prog="mocap")
    register(p.add_subparsers(dest="command"))
    args = p.parse_args(["report", "crossratio", "--images", "2", "--seed", "1", "--out",
                         str(tmp_path), "--crb-images", "0", "--estimators", "binary_com,grey_com"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "report.md" in out and "| grey_com |" in out
    assert (tmp_path / "report.md").exists()
    with pytest.raises(SystemExit):
        p.parse_args(["report", "crossratio", "--images", "0"])


def test_bad_arguments():
    with pytest.raises(StudyInputError, match="n_images"):
        run_study(n_images=1)
    with pytest.raises(StudyInputError, match="unknown estimator"):
        run_study(n_images=2, estimators=["nope"])
