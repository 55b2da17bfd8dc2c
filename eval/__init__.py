"""eval: the cross-ratio bar (2D and 3D), statistics with confidence intervals, reports.

>>> from eval import cross_ratio
>>> float(cross_ratio([[0, 0], [1, 0], [2, 0], [3, 0]]))
1.3333333333333333
"""

from detect.pattern import cross_ratio, order_collinear
from eval.bar3d import BarMetrics, bar_metrics, summarise_bar
from eval.stats import (
    SpreadTest,
    StatsInputError,
    Summary,
    bootstrap_spread_test,
    f_test,
    holm,
    pitman_morgan_test,
    summarise,
)

__all__ = [
    "BarMetrics",
    "SpreadTest",
    "StatsInputError",
    "Summary",
    "bar_metrics",
    "bootstrap_spread_test",
    "cross_ratio",
    "f_test",
    "holm",
    "order_collinear",
    "pitman_morgan_test",
    "summarise",
    "summarise_bar",
]
