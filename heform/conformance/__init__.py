"""A conformance suite for any live heform edge, spoken to over Zenoh as a set of test agents.

The suite holds its own LWE keys (one :class:`~agent_client.encrypted.EncryptedAgent` per test
agent), so it can check every result it gets back against the exact integers it encrypted.
Each case sends one documented situation (a valid step, a duplicate seq, a malformed message,
…), waits by condition for the documented answer, then checks that the edge still serves a
valid request. Test agents use ids from 1000 up and fleet ``conformance`` by default, so a run
does not disturb a real fleet.

>>> from heform.conformance import CASE_NAMES
>>> CASE_NAMES[0], "oversize" in CASE_NAMES
('edge_alive', True)
"""

from __future__ import annotations

from heform.conformance.cases import CASE_NAMES
from heform.conformance.runner import CaseResult, SuiteConfig, format_table, run_suite

__all__ = ["CASE_NAMES", "CaseResult", "SuiteConfig", "format_table", "run_suite"]
