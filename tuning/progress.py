"""The progress bar of a run (`tune(progress=True)`, the commands): a widget in a Jupyter kernel where ipywidgets is
installed (the `notebook` extra), else tqdm's text bar on stderr (a notebook shows it as text)."""

from __future__ import annotations

import importlib.util
import sys


def in_kernel() -> bool:
    """Running inside a Jupyter kernel (ipykernel), not a terminal's IPython or a script."""
    ip = sys.modules.get("IPython")
    try:
        return ip is not None and "IPKernelApp" in ip.get_ipython().config
    except Exception:  # no IPython shell, or an unusual one
        return False


def progress_bar(total: int, unit: str = "trial"):
    """A tqdm bar over `total` steps, refreshed at most twice a second."""
    if in_kernel() and importlib.util.find_spec("ipywidgets") is not None:
        from tqdm.notebook import tqdm as notebook_tqdm

        return notebook_tqdm(total=total, unit=unit, mininterval=0.5)
    from tqdm import tqdm

    return tqdm(total=total, file=sys.stderr, unit=unit, mininterval=0.5, dynamic_ncols=True)
