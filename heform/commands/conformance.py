"""``heform conformance``: check a live edge against docs/protocol.md, as a set of test agents."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Final

NAME: Final[str] = "conformance"
HELP: Final[str] = "Run the protocol conformance suite against a live edge over Zenoh."

# Kept here so that building the CLI parser does not import the protocol stack.
SUITE_FLEET: Final[str] = "conformance"
DEFAULT_TIMEOUT_S: Final[float] = 10.0
DEFAULT_PARAM_SET: Final[str] = "paper"
DEFAULT_AGENT_BASE: Final[int] = 1000
DEFAULT_CONCURRENT: Final[int] = 4
EXIT_FAILED: Final[int] = 1
EXIT_CONFIG: Final[int] = 2

log = logging.getLogger("heform.conformance")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the conformance flags."""
    from runtime.cli_args import add_fleet_argument, add_log_level_argument
    from runtime.zenoh_config import add_zenoh_arguments

    add_zenoh_arguments(parser)
    add_fleet_argument(parser, SUITE_FLEET, "fleet whose edge is tested")
    parser.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
        help=f"bound on every wait for an answer, seconds (default {DEFAULT_TIMEOUT_S:g})",
    )  # fmt: skip
    parser.add_argument(
        "--param-set", default=DEFAULT_PARAM_SET, metavar="NAME",
        help=f"parameter set of the test agents' keys (default {DEFAULT_PARAM_SET})",
    )  # fmt: skip
    parser.add_argument(
        "--agent-base", type=int, default=DEFAULT_AGENT_BASE, metavar="ID",
        help=f"first agent id the test agents use (default {DEFAULT_AGENT_BASE})",
    )  # fmt: skip
    parser.add_argument(
        "--concurrent", type=int, default=DEFAULT_CONCURRENT, metavar="N",
        help=f"agents stepping at once in concurrent_agents (default {DEFAULT_CONCURRENT})",
    )  # fmt: skip
    parser.add_argument(
        "--case", action="append", default=None, metavar="NAME",
        help="run only this case (repeatable; edge_alive always runs)",
    )  # fmt: skip
    parser.add_argument(
        "--json", action="store_true",
        help='print [{"case", "passed", "detail"}, …] on stdout instead of the table',
    )  # fmt: skip
    parser.add_argument(
        "--trust", type=Path, default=None, metavar="FILE",
        help="replies must be signed by a key in FILE (ed25519:<hex> lines; default: any key,"
        " but a valid signature)",
    )  # fmt: skip
    add_log_level_argument(parser, "WARNING")


def run(args: argparse.Namespace) -> int:
    """Open a client session, run every case, print the table (or JSON); 0 iff all pass."""
    from heform.conformance import CASE_NAMES, SuiteConfig, format_table, run_suite
    from heform.conformance.agents import SuiteAgent
    from protocol import keys as K
    from protocol.codec import SIZE_LIMITS
    from protocol.crypto.errors import CryptoError
    from protocol.crypto.params import get_preset
    from protocol.messages import MAX_AGENT_ID
    from protocol.wire import ProtocolError, context_for
    from runtime.process import setup_logging
    from runtime.zenoh_config import ZenohConfigError, ZenohOptions, open_session

    setup_logging(args.log_level, "conformance")
    # the test agents use ids agent_base … agent_base + ~40 (and neighbour labels above them)
    top = MAX_AGENT_ID - 64 - args.concurrent
    problems = []
    if args.timeout <= 0:
        problems.append("--timeout must be positive")
    if not 0 <= args.agent_base <= top:
        problems.append(f"--agent-base must be in 0…{top}")
    if not 2 <= args.concurrent <= 32:
        problems.append("--concurrent must be in 2…32")
    try:
        K.validate_fleet(args.fleet)
        params = get_preset(args.param_set)
        # a Register carries four Enc2 keys; it must fit the default limit (fast does not)
        register_bytes = 4 * params.rows * (params.n + 1) * context_for(params.name).ring.width
        if register_bytes > SIZE_LIMITS["register"]:
            problems.append(
                f"--param-set {params.name}: a Register of {register_bytes} bytes exceeds the "
                f"{SIZE_LIMITS['register']}-byte limit"
            )
        if not problems:
            # the test agents' encoding must fit the set's plaintext space (u64's does not)
            SuiteAgent(args.agent_base, params.name)
    except (ProtocolError, CryptoError, ValueError) as exc:
        problems.append(str(exc))
    trusted = None
    if args.trust is not None:
        from agent_client.trust import TrustFileError, load_trust_file

        try:
            trusted = load_trust_file(args.trust)
        except TrustFileError as exc:
            problems.append(str(exc))
    unknown = sorted(set(args.case or ()) - set(CASE_NAMES))
    if unknown:
        problems.append(f"unknown case(s) {unknown}; known: {', '.join(CASE_NAMES)}")
    if problems:
        print(f"heform conformance: error: {'; '.join(problems)}", file=sys.stderr)
        return EXIT_CONFIG
    config = SuiteConfig(
        fleet=args.fleet,
        timeout_s=args.timeout,
        param_set=get_preset(args.param_set).name,
        agent_base=args.agent_base,
        concurrent_agents=args.concurrent,
        trusted=trusted,
    )
    options = ZenohOptions.from_args(args)
    try:
        session = open_session(options, "client", timeout_s=args.timeout)
    except ZenohConfigError as exc:
        print(f"heform conformance: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    with session:
        results = run_suite(session, config, cases=args.case)
    if args.json:
        print(json.dumps([r.as_json() for r in results], indent=1))
    else:
        print(format_table(results))
    return 0 if all(r.passed for r in results) else EXIT_FAILED
