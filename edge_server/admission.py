"""Does a decoded step fit its agent's registration? (checked before the seq, so a refusal
never touches the seq state: docs/protocol.md §7)."""

from __future__ import annotations

from protocol.messages import StepRequest
from protocol.wire import ErrorCode, ProtocolError


def check_step_against(req: StepRequest, edges: dict[str, bool], param_set: str) -> None:
    """The step fits its registration: blocks of the registered parameter set, exactly the
    registered edges, estimator inputs exactly on the estimating ones (docs/protocol.md §7).

    These checks come before the seq check, so such a refusal never touches the seq state.
    """

    def refuse(code: ErrorCode, text: str) -> ProtocolError:
        return ProtocolError(code, text, seq=req.seq, agent_id=req.agent_id)

    # The decoder has checked that all blocks of the step name one set: the first one tells.
    named = req.edges[0].z.param_set
    if named != param_set:
        raise refuse(
            ErrorCode.WRONG_PARAM_SET,
            f"step blocks are of parameter set {named!r}, the key set is of {param_set!r}",
        )
    labels = [e.edge for e in req.edges]
    if sorted(labels) != sorted(edges):
        raise refuse(
            ErrorCode.MALFORMED,
            f"step edges {sorted(labels)} differ from the registered {sorted(edges)}",
        )
    for e in req.edges:
        if e.estimator is not None and not edges[e.edge]:
            raise refuse(
                ErrorCode.MALFORMED,
                f"estimator inputs on edge {e.edge}, which was registered as not estimating",
            )
        if e.estimator is None and edges[e.edge]:
            raise refuse(
                ErrorCode.MALFORMED,
                f"no estimator inputs on edge {e.edge}, which was registered as estimating",
            )


# -- the daemon --------------------------------------------------------------------------------
