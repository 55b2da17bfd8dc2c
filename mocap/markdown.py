"""Markdown tables: the one formatter of the suite's command line and reports.

Floats formatted, integers as integers, NaN as a dash.

>>> import pandas as pd
>>> print(markdown_table(pd.DataFrame({"rms_px": [0.012, float("nan")], "views": [3, 0]},
...                                   index=pd.Index(["cam0", "cam1"], name="camera"))))
| camera | rms_px | views |
|---|---|---|
| cam0 | 0.012 | 3 |
| cam1 | - | 0 |
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

__all__ = ["markdown_table", "measure_table"]


def markdown_table(df: pd.DataFrame, floatfmt: str = "{:.3f}", index: bool = True) -> str:
    """A DataFrame as a Markdown table (floats formatted with ``floatfmt``, NaN as a dash)."""
    cols = ([df.index.name or ""] if index else []) + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    ints = {c for c in df.columns if pd.api.types.is_integer_dtype(df[c])}
    for idx, row in zip(df.index, df.itertuples(index=False)):
        cells = [str(idx)] if index else []
        for col, v in zip(df.columns, row):
            if col in ints:
                cells.append(str(int(v)))
            elif isinstance(v, (float, np.floating)):
                cells.append("-" if not np.isfinite(v) else floatfmt.format(v))
            else:
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def measure_table(rows: Sequence[tuple[str, str]]) -> str:
    """A two-column ``| measure | value |`` Markdown table from (measure, value) pairs."""
    return "\n".join(["| measure | value |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows])
