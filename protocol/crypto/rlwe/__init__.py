"""A Ring-LWE/RGSW cryptosystem beside the paper's LWE scheme (128-bit parameter sets).

Modules (pure, no I/O):

* ``params``    — :class:`RingParamSet` and the presets (``rlwe-4096``, ``rlwe-8192``)
* ``primes``    — NTT-friendly primes, primitive 2n-th roots
* ``ntt``       — negacyclic NTT/INTT per RNS prime (numba) and a legible pure-Python loop
* ``rns``       — RNS polynomials: CRT, gadget decomposition, NTT-domain multiply-accumulate
* ``ciphertext``— the RLWE and RGSW ciphertext values and the seed expansion of ``a`` parts
* ``keys``      — the secret-key side: keygen, Enc, Enc2 (RGSW), Dec, the RGSW-of-zero pool
* ``evaluator`` — the public side: add, external product ×_C, batches (all an edge imports)
* ``noise``     — noise bounds of each product and of the law's chain; the parameter planner
* ``wire``      — byte layout and sizes of RLWE/RGSW, with and without seeded parts
* ``reference`` — an independent oracle on Python ints (naive negacyclic convolution)
* ``vectors``   — known-answer test vectors, verified with Python ints

See docs/crypto.md, "Ring-LWE/RGSW".
"""
