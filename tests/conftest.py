"""Fixtures shared by several test modules."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from protocol.crypto import kernels


@pytest.fixture
def restore_kernels() -> Iterator[None]:
    """Tests switch the compiled kernels off and on; leave the process as it was."""
    before = kernels.enabled()
    yield
    kernels.set_enabled(before)
