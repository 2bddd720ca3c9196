"""heform: homomorphically encrypted formation control at the edge (command line, benchmarks)."""

__version__ = "0.1.0"
