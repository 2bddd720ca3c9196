"""``python -m agent_client``: the same program as ``heform agent``."""

from __future__ import annotations

import sys

from runtime.process import limit_blas_threads

if __name__ == "__main__":
    limit_blas_threads()  # before numpy loads its BLAS (runtime/process.py)
    from agent_client.cli import main

    sys.exit(main())
