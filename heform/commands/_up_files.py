"""Where one ``heform up`` run keeps its files: endpoint, logs, metrics, state, keys and trust."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

# Lines of a failed child's log shown on stderr.
LOG_TAIL_LINES: Final[int] = 30


@dataclass
class RunFiles:
    """Where one run keeps its endpoint, logs, metrics and state."""

    host: str
    port: int
    endpoint: str
    run_dir: Path
    keep_dir: bool
    state_path: Path
    edge_metrics: Path
    agent_metrics: list[Path]
    logs: dict[str, Path] = field(default_factory=dict)

    @property
    def signing_key(self) -> Path:
        """The edge's reply-signing key (secret, 0600)."""
        return self.run_dir / "edge-signing.key"

    @property
    def trust_file(self) -> Path:
        """The agents' trust file: the edge's public key."""
        return self.run_dir / "trusted-edges.txt"


def run_files(host: str, port: int, run_dir: Path, keep_dir: bool, n_agents: int) -> RunFiles:
    """The run's file layout in ``run_dir``, with metrics and state of an earlier run removed."""
    state_path = run_dir / "sim_state.json"
    edge_metrics = run_dir / "edge_metrics.json"
    agent_metrics = [run_dir / f"agent{i + 1}_metrics.json" for i in range(n_agents)]
    # A kept run dir may hold an earlier run's files: they must not pass for this run's.
    for p in (state_path, edge_metrics, *agent_metrics):
        p.unlink(missing_ok=True)
    endpoint = f"tcp/{host}:{port}"
    return RunFiles(
        host, port, endpoint, run_dir, keep_dir, state_path, edge_metrics, agent_metrics
    )


def make_trust(files: RunFiles) -> None:
    """The edge's signing key (kept if the run dir has one) and the agents' trust file."""
    from agent_client.trust import write_trust_file
    from edge_server.signing import load_or_create_signing_key
    from protocol.auth import format_public_key

    signer = load_or_create_signing_key(files.signing_key)
    write_trust_file(files.trust_file, [format_public_key(signer.public_key)])


def tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    """The last ``lines`` lines of a child's log ("(no log)" if it cannot be read)."""
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def writable(path: Path) -> bool:
    """``path`` can be created or overwritten as a file (checked before a run, not after)."""
    if path.is_dir():
        return False
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path.parent, os.W_OK) and (not path.exists() or os.access(path, os.W_OK))
