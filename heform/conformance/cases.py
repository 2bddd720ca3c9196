"""The conformance cases: each sends one documented situation and checks the documented answer.

A case is a function ``(CaseContext) -> str``: it returns a one-line detail when the edge
behaved as docs/protocol.md says, and raises :class:`CaseFailure` (or records a deferred
failure) when it did not. Every error case ends by checking that the edge still serves a valid
step of the same agent (:meth:`CaseContext.healthy`). After each case the context checks what
every case implies: each reply decodes strictly and carries a valid signature of the edge over
the request it answers (protocol/auth.py; of a pinned key if the suite has a trust list), a
result names the agent of its key, no seq gets two results, and no reply arrived that no
request asked for.

The cases live by topic in registration, steps, malformed and signatures; this module fixes
their run order, which docs/protocol.md lists case by case.
"""

from __future__ import annotations

from typing import Final

from heform.conformance.context import Case
from heform.conformance.malformed import (
    case_agent_id_mismatch_register,
    case_agent_id_mismatch_step,
    case_bad_shape,
    case_bad_shape_length,
    case_bad_type_field,
    case_bad_type_key,
    case_estimator_extra,
    case_estimator_missing,
    case_malformed_msgpack,
    case_malformed_trailing_bytes,
    case_missing_field,
    case_missing_nil_field,
    case_out_of_range,
    case_oversize,
    case_unknown_agent,
    case_unknown_key_set,
    case_unsupported_version,
    case_wrong_param_set,
    case_wrong_param_set_unknown,
)
from heform.conformance.registration import (
    case_new_key_set,
    case_register,
    case_register_bad_key_set_id,
    case_register_idempotent,
    case_register_wrong_param_set,
    case_reregister_edges,
    case_reregister_estimating,
)
from heform.conformance.signatures import (
    case_replies_signed,
    case_signature_binds_request,
    case_status,
)
from heform.conformance.steps import (
    case_concurrent_agents,
    case_duplicate_seq,
    case_refusal_answered_per_request,
    case_stale_seq,
    case_step_evolve,
    case_step_refresh,
)

#: every case in run order (the runner adds ``edge_alive`` first)
CASES: Final[dict[str, Case]] = {
    "register": case_register,
    "register_idempotent": case_register_idempotent,
    "register_bad_key_set_id": case_register_bad_key_set_id,
    "register_wrong_param_set": case_register_wrong_param_set,
    "step_evolve": case_step_evolve,
    "step_refresh": case_step_refresh,
    "concurrent_agents": case_concurrent_agents,
    "new_key_set": case_new_key_set,
    "reregister_edges": case_reregister_edges,
    "reregister_estimating": case_reregister_estimating,
    "duplicate_seq": case_duplicate_seq,
    "stale_seq": case_stale_seq,
    "refusal_answered_per_request": case_refusal_answered_per_request,
    "malformed_msgpack": case_malformed_msgpack,
    "malformed_trailing_bytes": case_malformed_trailing_bytes,
    "unsupported_version": case_unsupported_version,
    "unknown_key_set": case_unknown_key_set,
    "unknown_agent": case_unknown_agent,
    "wrong_param_set": case_wrong_param_set,
    "wrong_param_set_unknown": case_wrong_param_set_unknown,
    "bad_shape": case_bad_shape,
    "bad_shape_length": case_bad_shape_length,
    "out_of_range": case_out_of_range,
    "oversize": case_oversize,
    "bad_type_key": case_bad_type_key,
    "bad_type_field": case_bad_type_field,
    "missing_field": case_missing_field,
    "missing_nil_field": case_missing_nil_field,
    "estimator_missing": case_estimator_missing,
    "estimator_extra": case_estimator_extra,
    "agent_id_mismatch_step": case_agent_id_mismatch_step,
    "agent_id_mismatch_register": case_agent_id_mismatch_register,
    "replies_signed": case_replies_signed,
    "signature_binds_request": case_signature_binds_request,
    "status": case_status,
}
CASE_NAMES: Final[tuple[str, ...]] = ("edge_alive", *CASES)
