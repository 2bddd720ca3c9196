"""The edge's evaluation workers: in the dispatcher thread, or in a process behind a pipe.

:func:`compute_result` is the whole job for one checked step (protocol.evaluate's pure
function plus the wire conversion). A :class:`ProcessWorker` runs it in a spawned process;
the pipe carries, per step, ``(key_set_id, Register bytes or None, step bytes)`` in and one of
``("ok", result bytes)``, ``("need_keys", None)`` (the worker evicted that key set: send the
Register along) or ``("error", (code, message))`` out; ``None`` stops the worker.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Literal

from protocol.codec import decode, encode
from protocol.control import dataflow as df
from protocol.convert import eval_keys_from_wire, inputs_from_wire, outputs_to_wire
from protocol.crypto import kernels
from protocol.messages import (
    Register,
    StepRequest,
    StepResult,
)
from protocol.wire import (
    ErrorCode,
    ProtocolError,
    context_for,
)


def compute_result(req: StepRequest, keys: df.EvalKeys, param_set: str, edge_id: str) -> StepResult:
    """The pure edge step: ciphertexts in, result ciphertexts out (no key, no plaintext)."""
    from protocol.evaluate import evaluate_step

    ctx = context_for(param_set)
    inputs = inputs_from_wire(req.edges, param_set)
    t0 = time.perf_counter()
    outputs = evaluate_step(ctx, keys, inputs)
    eval_ms = 1000.0 * (time.perf_counter() - t0)
    return StepResult(
        agent_id=req.agent_id,
        seq=req.seq,
        edge_id=edge_id,
        eval_ms=eval_ms,
        edges=outputs_to_wire(outputs),
    )


@dataclass
class Registration:
    """What the edge keeps per (agent, key set): the Register bytes and the decoded keys."""

    agent_id: int
    key_set_id: str
    param_set: str
    edges: dict[str, bool]
    raw: bytes
    keys: df.EvalKeys


@dataclass
class Task:
    """One request handed from a subscriber callback to a dispatcher thread."""

    kind: Literal["register", "step"]
    agent_id: int  # from the key expression: the identity the router's ACL vouches for
    payload: bytes
    received: float = field(default_factory=time.perf_counter)
    seq: int | None = None  # a step's seq as peeked at intake (None: unreadable)
    arrival: int = 0  # intake order of steps


class InlineWorker:
    """Evaluate in the dispatcher thread itself."""

    def __init__(self, edge_id: str) -> None:
        self.edge_id = edge_id

    def step(self, reg: Registration, req: StepRequest, payload: bytes) -> bytes:
        """Encoded StepResult for a checked request."""
        try:
            return encode(compute_result(req, reg.keys, reg.param_set, self.edge_id))
        except ProtocolError as exc:
            # Block checks (wrong set, bad shape, entry >= q) know no seq: the reply needs it.
            raise ProtocolError(exc.code, exc.message, seq=req.seq, agent_id=req.agent_id) from None

    def close(self) -> None:
        """Nothing to release."""


def _process_main(conn: Any, edge_id: str, cache_size: int) -> None:
    """Worker process: (key set, Register bytes or None, step bytes) in → result bytes out."""
    import signal

    # The parent handles SIGINT/SIGTERM and stops workers through the pipe.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    kernels.warm_up()
    keys: OrderedDict[str, tuple[df.EvalKeys, str]] = OrderedDict()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        ksid, reg_raw, payload = msg
        try:
            if reg_raw is not None:
                reg = decode(reg_raw, Register)
                keys[ksid] = (eval_keys_from_wire(reg.eval_keys, reg.param_set), reg.param_set)
                while len(keys) > cache_size:
                    keys.popitem(last=False)
            entry = keys.get(ksid)
            if entry is None:
                conn.send(("need_keys", None))
                continue
            keys.move_to_end(ksid)
            req = decode(payload, StepRequest, check_entries=False)
            result = compute_result(req, entry[0], entry[1], edge_id)
            conn.send(("ok", encode(result)))
        except ProtocolError as exc:
            conn.send(("error", (exc.code.value, exc.message)))
        except Exception as exc:  # report, never die: the parent answers INTERNAL
            text = f"internal error ({type(exc).__name__})"
            conn.send(("error", (ErrorCode.INTERNAL.value, text)))


class ProcessWorker:
    """One worker process behind a pipe; remembers which key sets it holds."""

    def __init__(self, edge_id: str, cache_size: int) -> None:
        ctx = mp.get_context("spawn")  # fork would copy zenoh's threads into the child
        self._conn, child = ctx.Pipe()
        self.cache_size = cache_size
        self.proc = ctx.Process(
            target=_process_main, args=(child, edge_id, cache_size), daemon=True
        )
        self.proc.start()
        child.close()
        self._held: OrderedDict[str, None] = OrderedDict()

    def step(self, reg: Registration, req: StepRequest, payload: bytes) -> bytes:
        """Encoded StepResult, sending the Register along when the worker lacks the keys."""
        for attempt in range(2):
            send_keys = attempt > 0 or reg.key_set_id not in self._held
            self._conn.send((reg.key_set_id, reg.raw if send_keys else None, payload))
            status, value = self._conn.recv()
            if status == "need_keys":
                self._held.pop(reg.key_set_id, None)
                continue
            self._held[reg.key_set_id] = None
            self._held.move_to_end(reg.key_set_id)
            while len(self._held) > self.cache_size:
                self._held.popitem(last=False)
            if status == "ok":
                return value
            code, message = value
            raise ProtocolError(ErrorCode(code), message, seq=req.seq, agent_id=req.agent_id)
        raise ProtocolError(ErrorCode.INTERNAL, "worker lost the keys", seq=req.seq)

    def close(self) -> None:
        """Stop the worker process."""
        with contextlib.suppress(OSError, BrokenPipeError):
            self._conn.send(None)
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self._conn.close()
