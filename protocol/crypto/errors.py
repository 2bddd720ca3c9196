"""Typed errors of the cryptosystem; every message carries the numbers involved."""

from __future__ import annotations


class CryptoError(ValueError):
    """Base class of every error raised by :mod:`protocol.crypto`."""


class ParameterError(CryptoError):
    """A parameter set is invalid or unknown."""


class PlaintextRangeError(CryptoError):
    """A message lies outside Z_p = [-p/2, p/2)."""


class CiphertextShapeError(CryptoError):
    """A ciphertext has the wrong shape for its operation or parameter set."""


class ParameterMismatchError(CryptoError):
    """Operands belong to different parameter sets."""


class ModulusRangeError(CryptoError):
    """A ciphertext entry lies outside Z_q."""


class PlaintextOverflowError(CryptoError):
    """A homomorphic result would leave Z_p (it would wrap silently)."""


class NoiseBudgetError(CryptoError):
    """A computation's noise would exceed L/2 and decrypt wrongly."""
