"""agent_client/api.py: the example in docs/usage.md runs as written (on a free port)."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest

from heform.supervisor import free_port

USAGE = Path(__file__).resolve().parents[1] / "docs" / "usage.md"


def _example() -> str:
    text = USAGE.read_text()
    section = text.split("## The Python API", 1)[1].split("\n## ", 1)[0]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "docs/usage.md lost its API example"
    return match.group(1)


@pytest.mark.live
def test_the_documented_example_steps_the_robot() -> None:
    code = _example().replace("tcp/127.0.0.1:7471", f"tcp/127.0.0.1:{free_port()}")
    out = io.StringIO()
    scope: dict[str, object] = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(USAGE), "exec"), scope)
    printed = out.getvalue()
    assert "after 5 encrypted steps" in printed, printed
    assert "rejected results: 0" in printed, printed
    u = scope["u"]
    assert isinstance(u, np.ndarray) and u.shape == (2,) and np.isfinite(u).all()
    assert np.abs(u).max() > 0  # a formation error gives a non-zero command
