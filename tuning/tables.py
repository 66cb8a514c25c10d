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


def to_markdown(df: pd.DataFrame, nan: str = "never") -> str:
    """A GitHub Markdown table (no extra dependency)."""
    def cell(v) -> str:
        if isinstance(v, float):
            return nan if math.isnan(v) else f"{v:.4g}"
        return str(v).replace("|", "\\|")

    head = "| " + " | ".join(map(str, df.columns)) + " |"
    rule = "|" + "|".join("---" for _ in df.columns) + "|"
    rows = ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, rule, *rows]) + "\n"
