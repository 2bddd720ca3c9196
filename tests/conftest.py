"""Fixtures shared by several test modules."""

from __future__ import annotations

from collections.abc import Iterator

from runtime.process import limit_blas_threads

limit_blas_threads()  # as every heform program does, before numpy loads its BLAS

import pytest  # noqa: E402

from protocol.crypto import kernels  # noqa: E402


@pytest.fixture
def restore_kernels() -> Iterator[None]:
    """Tests switch the compiled kernels off and on; leave the process as it was."""
    before = kernels.enabled()
    yield
    kernels.set_enabled(before)
