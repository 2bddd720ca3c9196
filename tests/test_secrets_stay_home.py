"""Secrets stay home: over a whole live run, nothing on the edge bus ``heform/**`` carries key
material or a plaintext measurement, and every payload there is a protocol message whose only
bulk is ciphertext blocks.

A recorder session subscribes to ``heform/**`` (data and liveliness) and to ``heform-sim/**``
(the robots' own plaintext link). The agents keep their key seeds in 0600 files (``--key-file``)
so that the test can re-derive each secret key exactly as the agent did (checked: the re-derived
evaluation keys hash to the agent's key_set_id) and search every recorded byte for it in every
encoding the codebase uses: wire little-endian entries, big-endian, 16-bit limbs in int64 and in
float64, 32-bit words in float64, decimal and hex text, and the seed itself (raw, hex, base64);
each also for −sk mod q. Measurements are searched as float64 (both byte orders), as text, and
as the quantised integers the agent encrypts.
"""

from __future__ import annotations

import base64
import json
import struct
import subprocess
import sys
import threading
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import zenoh
from live_fleet import assert_converged, fleet_dir

from agent_client.encrypted import EncryptedAgent
from agent_client.keyfile import KeyThenFreshRng, read_seed
from protocol import keys as K
from protocol import sim_messages as S
from protocol.auth import ATTACHMENT_BYTES
from protocol.codec import decode
from protocol.control.encoding import Encoding
from protocol.control.quantizers import quantize_log
from protocol.control.scenario import build_scenario
from protocol.convert import eval_keys_to_wire
from protocol.crypto.params import get_preset
from protocol.messages import key_set_id
from protocol.wire import CiphertextBlock, WireModel
from runtime.zenoh_config import ZenohOptions, open_session

FLEET: Final[str] = "default"
PRESET: Final[str] = "paper"
DURATION_S: Final[float] = 10.0
# Bytes a message may carry besides its ciphertext data: field names, ids, seq, shapes.
METADATA_BYTES_MAX: Final[int] = 1024
# Patterns shorter than this are too likely to occur by chance in ~50 MB of ciphertext.
MIN_PATTERN: Final[int] = 8
# Every field a heform/** message may carry that is not a ciphertext block.
METADATA_FIELDS: Final[frozenset[str]] = frozenset(
    {"v", "type", "agent_id", "param_set", "key_set_id", "edge", "estimating", "seq", "mode",
     "edge_id", "eval_ms", "code", "message", "uptime_s", "agents_cached", "cache_capacity",
     "queue_depth", "served", "errors", "workers", "kind", "width", "shape", "estimator",
     "compensation", "xi_next"}
)  # fmt: skip


@dataclass
class Recorder:
    """Everything one run puts on heform/** and heform-sim/**."""

    bus: list[tuple[str, bytes, Any]] = field(default_factory=list)  # key, payload, attachment
    tokens: list[tuple[str, str]] = field(default_factory=list)
    sim: list[tuple[str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_bus(self, sample: zenoh.Sample) -> None:
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        with self.lock:
            self.bus.append((str(sample.key_expr), sample.payload.to_bytes(), att))

    def on_token(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.tokens.append((str(sample.key_expr), str(sample.kind)))

    def on_sim(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.sim.append((str(sample.key_expr), sample.payload.to_bytes()))


def find_patterns(haystack: bytes, patterns: dict[bytes, str]) -> list[tuple[str, int]]:
    """(label, offset) of every occurrence of any pattern (each ≥ 8 bytes) in ``haystack``.

    An 8-byte prefix filter over the 8 alignments (numpy), then an exact comparison.
    """
    by_prefix: dict[int, list[bytes]] = {}
    for p in patterns:
        assert len(p) >= MIN_PATTERN, p
        by_prefix.setdefault(int.from_bytes(p[:8], "little"), []).append(p)
    prefixes = np.array(sorted(by_prefix), dtype=np.uint64)
    hits: list[tuple[str, int]] = []
    for off in range(8):
        n = (len(haystack) - off) // 8
        if n <= 0:
            continue
        words = np.frombuffer(haystack, dtype="<u8", count=n, offset=off)
        for i in np.nonzero(np.isin(words, prefixes))[0]:
            pos = off + 8 * int(i)
            for p in by_prefix[int(words[i])]:
                if haystack.startswith(p, pos):
                    hits.append((patterns[p], pos))
    return hits


def _limbs(x: int, k: int) -> list[int]:
    return [(x >> (16 * t)) & 0xFFFF for t in range(k)]


def key_patterns(sk: Iterable[int], q: int, width: int, seed: bytes, tag: str) -> dict[bytes, str]:
    """Every encoding of a secret key (and of −sk) and of its seed that the codebase uses."""
    k = max(1, ((q - 1).bit_length() + 15) // 16)
    words = (k + 1) // 2
    out: dict[bytes, str] = {
        seed: f"{tag} seed", seed.hex().encode(): f"{tag} seed hex",
        seed.hex().upper().encode(): f"{tag} seed HEX",
        base64.b64encode(seed).rstrip(b"="): f"{tag} seed base64",
        base64.urlsafe_b64encode(seed).rstrip(b"="): f"{tag} seed base64url",
    }  # fmt: skip
    for j, s in enumerate(sk):
        for sign, x in (("sk", s % q), ("-sk", (-s) % q)):
            if x < 2**40:
                continue  # (never for a uniform secret mod 10^24; a tiny value is no pattern)
            name = f"{tag} {sign}[{j}]"
            limbs = _limbs(x, k)
            out[x.to_bytes(width, "little")] = f"{name} LE (wire, uint16 limbs)"
            out[x.to_bytes(width, "big")] = f"{name} BE"
            out[b"".join(v.to_bytes(8, "little") for v in limbs)] = f"{name} int64 limbs"
            out[struct.pack(f"<{k}d", *limbs)] = f"{name} float64 limbs"
            ws = [(x >> (32 * t)) & 0xFFFFFFFF for t in range(words)]
            out[struct.pack(f"<{words}d", *ws)] = f"{name} float64 words"
            out[str(x).encode()] = f"{name} decimal"
            out[f"{x:x}".encode()] = f"{name} hex"
    return out


def measurement_patterns(meas: Iterable[S.Measurement], q: int, width: int) -> dict[bytes, str]:
    """Each measured coordinate (float64 both orders, text) and the integers it quantises to."""
    scenario = build_scenario("triangle", None)
    enc = Encoding()
    out: dict[bytes, str] = {}
    for msg in meas:
        law = scenario.agent_law(msg.robot)
        m = msg.to_agent_measurement()
        values = [c for n in msg.neighbours for c in (n.x, n.y)]
        errors = law.distance_errors(m)
        ints: list[int] = []
        for e in law.edges:
            z = law.z(m, e)
            norm = float(np.hypot(*z))
            values += [float(z[0]), float(z[1]), norm, 1 / norm, errors[e.edge]]
            ints += [int(v) for v in quantize_log(z, enc.sp_z)[0]]
            ints.append(int(quantize_log(np.array([1 / norm]), enc.sp_zinv)[0][0]))
            ints.append(int(quantize_log(np.array([errors[e.edge]]), enc.sp_e)[0][0]))
        name = f"robot {msg.robot} t={msg.t}"
        for v in values:
            if v == 0.0:
                continue
            out[struct.pack(">d", v)] = f"{name} float64 BE {v!r}"
            out[struct.pack("<d", v)] = f"{name} float64 LE {v!r}"
            text = repr(v).encode()
            if len(text) >= MIN_PATTERN:
                out[text] = f"{name} text {v!r}"
        for i in ints:
            if i != 0:
                out[(i % q).to_bytes(width, "little")] = f"{name} quantised {i} (wire)"
    return out


def _blocks(model: WireModel) -> list[CiphertextBlock]:
    """Every ciphertext block in a decoded message; asserts everything else is metadata."""
    found: list[CiphertextBlock] = []

    def walk(node: Any, name: str) -> None:
        if isinstance(node, CiphertextBlock):
            found.append(node)
        elif isinstance(node, WireModel):
            for f in type(node).model_fields:
                walk(getattr(node, f), f)
        elif isinstance(node, tuple | list):
            for v in node:
                walk(v, name)
        elif node is not None:
            assert name in METADATA_FIELDS, f"field {name!r} ({type(node).__name__})"
            assert not isinstance(node, bytes | bytearray), f"bytes outside a block: {name}"

    walk(model, "")
    return found


def test_no_secret_and_no_plaintext_crosses_the_edge_bus(tmp_path: Path) -> None:
    rec = Recorder()
    keys = [tmp_path / f"agent{i}.key" for i in range(3)]
    with fleet_dir(tmp_path) as f:
        f.start_router()
        s = f.obs.session
        subs = [
            s.declare_subscriber(f"{K.PREFIX}/**", rec.on_bus),
            s.liveliness().declare_subscriber(f"{K.PREFIX}/**", rec.on_token, history=True),
            s.declare_subscriber(f"{S.SIM_PREFIX}/**", rec.on_sim),
        ]
        f.start_edge()
        f.start_agents(3, "--preset", PRESET, per_agent=lambda i: ["--key-file", str(keys[i])])
        f.start_sim(duration=DURATION_S)
        out = f.finish()
        f.stop("edge-1")
        for sub in subs:
            sub.undeclare()
    assert_converged(out, tol_mu=0.05, tol_d=0.05)  # 100 steps: on its way, not yet settled
    with rec.lock:
        bus, tokens, sim = list(rec.bus), list(rec.tokens), list(rec.sim)

    # The secret keys, re-derived from the key files as the agents derived them.
    params = get_preset(PRESET)
    scenario = build_scenario("triangle", None)
    patterns: dict[bytes, str] = {}
    for i, path in enumerate(keys):
        assert path.stat().st_mode & 0o077 == 0
        seed = read_seed(path, agent_id=i, param_set=params.name)
        agent = EncryptedAgent(scenario.agent_law(i), params, rng=KeyThenFreshRng(seed),
                               estimator=scenario.estimator)  # fmt: skip
        assert key_set_id(eval_keys_to_wire(agent.eval_keys)) == out["agents"][i]["key_set_id"]
        sk = agent._sk.ints(agent.ctx.ring)
        width = agent.ctx.ring.width
        patterns |= key_patterns(sk, params.q, width, seed, f"agent {i}")
        agent.close()
    measurements = [S.decode_as(p, S.Measurement) for k, p in sim if k.endswith("/measurement")]
    assert len(measurements) >= 3 * out["steps"]
    patterns |= measurement_patterns(measurements, params.q, width)

    # 1. Nothing of it anywhere on heform/**: payloads, attachments, key expressions.
    haystack = b"\x00".join(
        b"\x00".join((k.encode(), p, a or b"")) for k, p, a in bus
    ) + b"\x00".join(k.encode() for k, _ in tokens)
    hits = find_patterns(haystack, patterns)
    by_type = Counter(k.rsplit("/", 1)[-1] for k, _, _ in bus)
    print(
        f"[reliability] secrets: {len(bus)} messages on heform/** ({len(haystack) / 1e6:.1f} MB,"
        f" {by_type}), {len(tokens)} token events, {len(sim)} sim-link messages;"
        f" {len(patterns)} patterns searched, {len(hits)} found"
    )
    assert hits == [], hits[:10]

    # 2. Every payload is a strict protocol message; its bulk is ciphertext, nothing else.
    # Attachments: only on edge replies, each the edge's 96-byte signature (protocol/auth.py).
    for k, _, a in bus:
        if k.rsplit("/", 1)[-1] in ("result", "register_ack", "error"):
            assert a is not None and len(a) == ATTACHMENT_BYTES, k
        else:
            assert a is None, f"attachment on {k}"
    for k, p, _ in bus:
        msg = decode(p, K.expected_type(k))
        blocks = _blocks(msg)
        overhead = len(p) - sum(len(b.data) for b in blocks)
        assert overhead <= METADATA_BYTES_MAX, (k, overhead)
        if msg.type in ("register", "step"):
            assert blocks and overhead < 0.01 * len(p), (k, overhead, len(p))
        elif msg.type == "result":
            assert blocks, k
        else:
            assert not blocks and len(p) <= METADATA_BYTES_MAX, k
    assert set(by_type) <= {"register", "register_ack", "step", "result",
                                               "status", "error"}  # fmt: skip
    assert by_type.get("error", 0) == 0
    # Tokens carry no payload: the edge's, and each agent's once it is warmed up.
    edge_tokens = [t for t, _ in tokens if "/edge/" in t]
    agent_tokens = {t for t, _ in tokens if "/agent/" in t}
    assert len(edge_tokens) + sum(1 for t, _ in tokens if t in agent_tokens) == len(tokens)
    assert all(K.parse_edge_key(t).channel == "alive" for t in edge_tokens)
    assert agent_tokens == {K.agent_alive_key(FLEET, i) for i in range(3)}
    # 3. The sim link carried the plaintext, and only there (sanity of the search itself).
    sim_hay = b"\x00".join(p for _, p in sim)
    assert find_patterns(sim_hay, {k: v for k, v in patterns.items() if "float64 BE" in v})


def test_a_default_heform_up_run_has_keys_no_public_seed_rebuilds(tmp_path: Path) -> None:
    """The README's path (``heform up``, no key flags): the keys come from the OS.

    The review rebuilt agent 1's key from the world seed heform up passed to every agent. Here
    an observer records a default run; no seed a user could guess (the world seed, 0…15, the
    agent ids) gives any agent's key set, two runs on the same seed have different key sets,
    and the measurements stay off the edge bus.
    """
    from agent_client.config import agent_rng
    from heform.supervisor import free_port

    rec = Recorder()
    runs = []
    for _ in range(2):
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "heform", "up", "--listen", endpoint, "--lockstep",
             "--duration", "2", "--json", "--rerun", "off", "--seed", "0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        session = None
        try:
            if not runs:  # record the first run's bus from as early as its router accepts
                session = open_session(ZenohOptions(connect=(endpoint,)), timeout_s=60)
                subs = [
                    session.declare_subscriber(f"{K.PREFIX}/**", rec.on_bus),
                    session.declare_subscriber(f"{S.SIM_PREFIX}/**", rec.on_sim),
                ]
            out, err = proc.communicate(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
            if session is not None:
                for sub in subs:
                    sub.undeclare()
                session.close()
        assert proc.returncode == 0, err[-3000:]
        runs.append(json.loads(out))
    first, second = ({a["key_set_id"] for a in r["agents"]} for r in runs)
    assert len(first) == 3 and not first & second
    assert all(r["insecure_key_seed"] is None for r in runs)
    assert all(a["insecure_key_seed"] is None for r in runs for a in r["agents"])
    assert runs[0]["security_bits"] < 64 and runs[0]["demonstration"] is True

    params = get_preset(PRESET)
    scenario = build_scenario("triangle", None)
    rebuilt = set()
    for seed in range(16):
        for i in range(3):
            rng = agent_rng(i, insecure_key_seed=seed, key_seed=None)
            agent = EncryptedAgent(scenario.agent_law(i), params, rng=rng,
                                   estimator=scenario.estimator)  # fmt: skip
            rebuilt.add(key_set_id(eval_keys_to_wire(agent.eval_keys)))
            agent.close()
    assert not rebuilt & (first | second)

    with rec.lock:
        bus, sim = list(rec.bus), list(rec.sim)
    steps = [p for k, p, _ in bus if k.endswith("/step")]
    assert steps, "the observer saw no step of the run"
    assert {decode(p, K.expected_type(k)).key_set_id for k, p, _ in bus
            if k.endswith("/step")} <= first  # fmt: skip
    measurements = [S.decode_as(p, S.Measurement) for k, p in sim if k.endswith("/measurement")]
    assert measurements
    width = EncryptedAgent(scenario.agent_law(0), params).ctx.ring.width
    patterns = measurement_patterns(measurements, params.q, width)
    haystack = b"\x00".join(p for _, p, _ in bus)
    assert find_patterns(haystack, patterns) == []
