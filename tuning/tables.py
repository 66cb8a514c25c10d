"""Plain-text tables a person can read."""

from __future__ import annotations

import math

import pandas as pd


def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "never"
        return f"{v:.4g}"
    return str(v)


def format_table(df: pd.DataFrame, nan: str = "never") -> str:
    """NaN prints as `nan` (default "never", for convergence times); floats with 4 significant digits."""
    out = df.copy()
    for c in out.columns:
        if pd.api.types.is_float_dtype(out[c]):
            out[c] = [(nan if (isinstance(v, float) and math.isnan(v)) else _fmt(v)) for v in out[c]]
    with pd.option_context("display.width", 250, "display.max_columns", 80, "display.max_colwidth", 60):
        return out.to_string(index=False)
