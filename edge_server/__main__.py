"""``python -m edge_server``: the same program as ``heform edge``."""

from __future__ import annotations

import sys

from runtime.process import limit_blas_threads

if __name__ == "__main__":
    limit_blas_threads()  # before numpy loads its BLAS (runtime/process.py)
    from edge_server.cli import main

    sys.exit(main())
