"""heform: homomorphically encrypted formation control at the edge (command line, benchmarks).

Importing it has no side effects: the programs limit BLAS threads themselves
(runtime.process.limit_blas_threads, called by ``heform``'s main and each daemon's).
"""

__version__ = "0.1.0"
