"""``mocap report crossratio``: the study's cross-ratio experiment, reproduced, as a report."""

from __future__ import annotations

import time

from studio.args import positive_int

__all__ = ["cmd_report_crossratio", "register"]


def cmd_report_crossratio(args) -> int:
    """Run the study on the simulated camera, write the report, print the headline table."""
    from eval.crossratio_study import run_study
    from eval.report_crossratio import headline_table, write_report

    if args.images < 2:
        from studio.inputs import RunInputError

        raise RunInputError(f"--images must be at least 2, got {args.images}")
    t0 = time.perf_counter()
    ests = None if not args.estimators else [e.strip() for e in args.estimators.split(",") if e.strip()]
    res = run_study(n_images=args.images, seed=args.seed, estimators=ests,
                    crb_images=min(args.crb_images, args.images))
    path = write_report(res, args.out)
    dt = time.perf_counter() - t0
    n_img = 4 * args.images
    print(f"wrote {path}: 4 sets x {args.images} images ({n_img} images), "
          f"{len(res.params['estimators'])} estimators, seed {args.seed}, {dt:.1f} s")
    from studio.tables import markdown_table

    print(markdown_table(headline_table(res), "{:.5f}"))
    print("std: CR std of the bare sets; bias: mean CR - 4/3 of the taped sets (true CR 4/3)")
    return 0


def register(sub) -> None:
    """Add ``report`` (with its ``crossratio`` subcommand) to ``mocap``'s subparsers ``sub``."""
    r = sub.add_parser("report", help="generate an accuracy report")
    rsub = r.add_subparsers(dest="report", metavar="REPORT", parser_class=type(r))
    rsub.required = True
    c = rsub.add_parser("crossratio", help="the study's cross-ratio bar experiment: 4 sets "
                        "(3 m, 6 m; bare, taped) on the simulated study camera, every estimator")
    c.add_argument("--images", type=positive_int, default=60, help="images per set (default 60)")
    c.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    c.add_argument("--out", default="out/crossratio", help="report folder (default out/crossratio)")
    c.add_argument("--crb-images", type=int, default=6, dest="crb_images",
                   help="images per set whose markers get a Cramér-Rao bound (default 6)")
    c.add_argument("--estimators", default=None,
                   help="comma-separated estimators (default: every one in detect.ESTIMATORS)")
    c.set_defaults(func=cmd_report_crossratio)
