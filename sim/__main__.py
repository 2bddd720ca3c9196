"""``python -m sim``: the same program as ``heform sim``."""

from __future__ import annotations

import sys

from runtime.process import limit_blas_threads

if __name__ == "__main__":
    limit_blas_threads()  # before numpy loads its BLAS (runtime/process.py)
    from sim.cli import main

    sys.exit(main())
