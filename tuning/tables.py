"""Plain-text and Markdown tables a person can read."""

from __future__ import annotations

import math

import pandas as pd


def cell(v, nan: str = "never") -> str:
    """Floats with 4 significant digits; NaN as `nan` (default "never", for convergence times)."""
    if isinstance(v, float):
        return nan if math.isnan(v) else f"{v:.4g}"
    return str(v)


def format_table(df: pd.DataFrame, nan: str = "never") -> str:
    out = df.copy()
    for c in out.columns:
        if pd.api.types.is_float_dtype(out[c]):
            out[c] = [cell(v, nan) for v in out[c]]
    with pd.option_context("display.width", 250, "display.max_columns", 80, "display.max_colwidth", 60):
        return out.to_string(index=False)


def to_markdown(df: pd.DataFrame, nan: str = "never") -> str:
    """A GitHub Markdown table (no extra dependency)."""
    def md(v) -> str:
        return cell(v, nan).replace("|", "\\|")

    head = "| " + " | ".join(map(md, df.columns)) + " |"
    rule = "|" + "|".join("---" for _ in df.columns) + "|"
    rows = ["| " + " | ".join(md(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, rule, *rows]) + "\n"
