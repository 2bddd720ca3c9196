"""Run the conformance cases in order against the edge of one fleet and tabulate the outcome."""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from heform.conformance.cases import CASES
from heform.conformance.client import SuiteLink
from heform.conformance.context import CaseContext, CaseFailure, SuiteConfig
from protocol import keys as K

if TYPE_CHECKING:
    import zenoh

__all__ = ["CaseResult", "SuiteConfig", "format_table", "run_suite"]

log = logging.getLogger("heform.conformance")

#: table column width of the case names; details are cut to keep one line per case
NAME_WIDTH: Final = 27
DETAIL_WIDTH: Final = 150


@dataclass(frozen=True)
class CaseResult:
    """The outcome of one case."""

    case: str
    passed: bool
    detail: str
    seconds: float = 0.0

    def as_json(self) -> dict[str, object]:
        """The --json record: case, passed, detail."""
        return {"case": self.case, "passed": self.passed, "detail": self.detail}


def run_suite(
    session: zenoh.Session,
    config: SuiteConfig,
    *,
    cases: Sequence[str] | None = None,
    on_result: Callable[[CaseResult], None] | None = None,
) -> list[CaseResult]:
    """The cases (default all; ``edge_alive`` always) against the edge of ``config.fleet``."""
    unknown = sorted(set(cases or ()) - set(CASES) - {"edge_alive"})
    if unknown:
        raise ValueError(f"unknown case(s) {unknown}; known: {', '.join(CASES)}")
    selected = {n: c for n, c in CASES.items() if cases is None or n in cases}
    link = SuiteLink(session, config.fleet)
    results: list[CaseResult] = []

    def record(result: CaseResult) -> None:
        results.append(result)
        log.info("%s %s: %s", "PASS" if result.passed else "FAIL", result.case, result.detail)
        if on_result is not None:
            on_result(result)

    try:
        t0 = time.monotonic()
        edges = link.edges.wait_alive(config.timeout_s)
        seconds = time.monotonic() - t0
        if not edges:
            record(CaseResult("edge_alive", False, _no_edge(config, session), seconds))
            for name in selected:
                record(CaseResult(name, False, f"not run: no live edge on fleet {config.fleet!r}"))
            return results
        note = "" if len(edges) == 1 else " (the contract allows one edge per fleet at a time)"
        record(CaseResult("edge_alive", True, f"liveliness token of {', '.join(edges)}{note}"))
        ids = itertools.count(config.agent_base)
        for name, case in selected.items():
            record(_run_case(name, case, CaseContext(link, config, ids, edges)))
    finally:
        link.close()
    return results


def _no_edge(config: SuiteConfig, session: zenoh.Session) -> str:
    """Which fleet was tried, and which edges the router knows on any fleet (a hint)."""
    text = (
        f"no liveliness token on heform/{config.fleet}/edge/*/alive within "
        f"{config.timeout_s:g} s (fleet {config.fleet!r})"
    )
    others = alive_edges(session)
    if not others:
        return text + "; no edge is alive on this router on any fleet"
    fleets = sorted({fleet for fleet, _ in others})
    listed = ", ".join(f"{edge} on fleet {fleet!r}" for fleet, edge in others[:8])
    return (
        f"{text}; alive on this router: {listed}"
        f"{' …' if len(others) > 8 else ''} (run with --fleet {fleets[0]}, or start the edge "
        f"with --fleet {config.fleet})"
    )


def alive_edges(session: zenoh.Session, timeout_s: float = 1.0) -> list[tuple[str, str]]:
    """(fleet, edge_id) of every edge token on the router: a liveliness query on
    ``heform/*/edge/*/alive`` (empty if the query fails)."""
    found: set[tuple[str, str]] = set()
    try:
        for reply in session.liveliness().get(f"{K.PREFIX}/*/edge/*/alive", timeout=timeout_s):
            if reply.ok is None:
                continue
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 5 and parts[2] == "edge" and parts[4] == "alive":
                found.add((parts[1], parts[3]))
    except Exception as exc:  # a hint only: the verdict stands without it
        log.debug("liveliness query failed: %s", exc)
    return sorted(found)


def _run_case(name: str, case: Callable[[CaseContext], str], ctx: CaseContext) -> CaseResult:
    """One case: its own verdict, deferred failures, the after-case checks, edge crashes."""
    t0 = time.monotonic()
    lost_before = ctx.link.edges.lost_count()
    failure: str | None = None
    detail = ""
    try:
        detail = case(ctx)
    except CaseFailure as exc:
        failure = str(exc)
    except Exception as exc:  # a bug of the suite, or an edge answer it cannot digest
        log.exception("case %s", name)
        failure = f"suite error: {type(exc).__name__}: {exc}"
    problems = [*ctx.deferred, *ctx.close()]
    if ctx.link.edges.lost_count() > lost_before:
        problems.append(f"edge liveliness token vanished during the case: {ctx.link.edges.lost}")
    seconds = time.monotonic() - t0
    if failure is None and not problems:
        return CaseResult(name, True, detail, seconds)
    return CaseResult(name, False, "; ".join([*([failure] if failure else []), *problems]), seconds)


def format_table(results: list[CaseResult]) -> str:
    """A fixed-width pass/fail table with a summary line."""
    lines = [f"{'case':<{NAME_WIDTH}} {'result':<6} {'time':>6}  detail"]
    for r in results:
        detail = r.detail if len(r.detail) <= DETAIL_WIDTH else r.detail[: DETAIL_WIDTH - 1] + "…"
        verdict = "PASS" if r.passed else "FAIL"
        lines.append(f"{r.case:<{NAME_WIDTH}} {verdict:<6} {r.seconds:5.2f}s  {detail}")
    passed = sum(r.passed for r in results)
    lines.append(f"{passed}/{len(results)} cases passed")
    return "\n".join(lines)
