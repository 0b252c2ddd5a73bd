#!/usr/bin/env python3
"""The benchmark suite from a source checkout: `python bench/run.py [options]` is
`python -m bvhcl bench [options]` (see bench/README.md, or --help)."""
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from bvhcl.bench import main  # noqa: E402
from bvhcl.cli import run_reporting_errors  # noqa: E402

if __name__ == "__main__":
    sys.exit(run_reporting_errors("bench/run.py", main, sys.argv[1:]))
