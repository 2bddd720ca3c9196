"""Tests of protocol.crypto.rng: reproducibility, independence, distributions, os.urandom."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.crypto import rng as rng_module
from protocol.crypto.rng import CryptoRng


def test_from_seed_is_reproducible() -> None:
    a, b = CryptoRng.from_seed(42), CryptoRng.from_seed(42)
    assert a.bytes(64) == b.bytes(64)
    assert (a.uniform_below(1000, 50) == b.uniform_below(1000, 50)).all()
    assert a.reproducible and b.reproducible
    assert CryptoRng.from_seed("run-7").bytes(16) == CryptoRng.from_seed("run-7").bytes(16)


def test_different_seeds_differ() -> None:
    streams = [CryptoRng.from_seed(s).bytes(32) for s in (0, 1, -1, 255, 256, "0", "1")]
    assert len(set(streams)) == len(streams)


def test_default_constructor_uses_os_urandom(monkeypatch: pytest.MonkeyPatch) -> None:
    a, b = CryptoRng(), CryptoRng()
    assert a.bytes(32) != b.bytes(32)
    assert not a.reproducible
    calls: list[int] = []

    def fake(n: int) -> bytes:
        calls.append(n)
        return bytes(n)

    monkeypatch.setattr(rng_module.os, "urandom", fake)
    c, d = CryptoRng(), CryptoRng()
    assert calls == [32, 32]  # the AES-256 key comes from os.urandom
    assert c.bytes(32) == d.bytes(32)


def test_key_length_is_checked() -> None:
    with pytest.raises(ValueError, match="32 bytes, got 16"):
        CryptoRng(bytes(16))


def test_spawn_gives_independent_streams() -> None:
    parent = CryptoRng.from_seed(3)
    x, y = parent.spawn("a"), parent.spawn("a")
    assert x.bytes(32) != y.bytes(32)  # the parent advanced between the two spawns
    assert CryptoRng.from_seed(3).spawn("a").bytes(32) == CryptoRng.from_seed(3).spawn("a").bytes(
        32
    )


@pytest.mark.parametrize("bound", [3, 10, 1000])
def test_uniform_below_is_unbiased(bound: int) -> None:
    n = 200 * bound if bound < 1000 else 200_000
    draws = CryptoRng.from_seed(f"chi2/{bound}").uniform_below(bound, n)
    assert draws.min() >= 0 and draws.max() < bound
    counts = np.bincount(draws, minlength=bound)
    expected = n / bound
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    dof = bound - 1
    # mean dof, sd √(2·dof): six standard deviations is a bound no unbiased stream breaks
    assert chi2 < dof + 6 * np.sqrt(2 * dof) + 10


def test_uniform_below_edges() -> None:
    r = CryptoRng.from_seed(1)
    assert (r.uniform_below(1, 10) == 0).all()
    big = r.uniform_below(1 << 62, 1000)
    assert big.min() >= 0 and big.max() < 1 << 62 and big.max() > 1 << 61
    with pytest.raises(ValueError, match="bound"):
        r.uniform_below(0, 1)
    s = r.uniform_symmetric(5, 10_000)
    assert s.min() == -5 and s.max() == 5


@pytest.mark.parametrize("sigma", [1.0, 3.2, 20.0])
def test_discrete_gaussian_variance(sigma: float) -> None:
    x = CryptoRng.from_seed(f"dg/{sigma}").discrete_gaussian(sigma, 100_000)
    assert abs(float(x.mean())) < 5 * sigma / np.sqrt(len(x))
    assert float(x.var()) == pytest.approx(sigma**2, rel=0.03)
    assert int(np.abs(x).max()) <= int(np.ceil(12 * sigma))


def test_ternary() -> None:
    t = CryptoRng.from_seed(2).ternary(30_000)
    counts = np.bincount(t + 1, minlength=3)
    assert set(np.unique(t).tolist()) == {-1, 0, 1}
    assert (np.abs(counts - 10_000) < 600).all()
