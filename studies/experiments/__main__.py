"""`python -m studies.experiments NAME [NAME ...]` (see the package's docstring)."""

import sys

from studies.experiments import main
from tuning.cli import run_cli

if __name__ == "__main__":
    sys.exit(run_cli(main))
