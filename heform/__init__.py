"""heform: homomorphically encrypted formation control at the edge (command line, benchmarks)."""

import os as _os

# One BLAS thread per process: on this project's 2-core targets, BLAS threads fighting the
# other processes of a fleet made ×_C at N = 120 16× slower (8 ms instead of 0.5 ms). Set
# before numpy is first imported by any heform command; an explicit setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
