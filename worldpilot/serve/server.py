"""`worldpilot serve`: a checkpoint behind a websocket + msgpack server that openpi clients can talk to.

On connect the server sends the policy's metadata; then each binary message is one observation (see
`worldpilot.serve.protocol`) and each reply is `{"actions": (K, A) float32, "server_timing": {...}}` or
`{"error": {"field", "code", "message"}}`. A bad request never closes the connection. `--request-keys
openpi-libero` takes openpi's LIBERO client's key names; `--error-mode openpi` sends an error as a text frame
(openpi's client raises it as `RuntimeError`, where a map would fail later on a missing "actions" key).

Inference runs on one worker thread. Requests that arrive while it is busy wait in a queue and are run
together through `policy.infer_batch` (up to `max_batch`; the policy is a `BatchPolicy`,
worldpilot/runtime/interface.py). `GET /healthz` answers 200 on the same port. SIGTERM (or `.stop()`) stops accepting
connections, answers what is in flight, then closes connections with 1001 (going away).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import hmac
import http
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Self

import numpy as np
import websockets
from websockets.asyncio.server import Request as HttpRequest
from websockets.asyncio.server import ServerConnection, serve

from worldpilot import msgpack_numpy
from worldpilot.runtime.interface import require_batch_policy
from worldpilot.runtime.prior_plan import PriorPlan
from worldpilot.serve.protocol import (
    PROTOCOL_VERSION,
    ObsSpec,
    Request,
    RequestError,
    ServerError,
    parse_request,
    request_key_map,
)
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.wam.common import WAM_HELP, wam_ref

log = logging.getLogger("worldpilot.serve")
DEFAULT_MAX_MESSAGE_BYTES = 16 << 20  # 16 MiB: 3 cameras at 224x224 are 0.45 MB
ERROR_MODES = ("worldpilot", "openpi")


@dataclass
class _Pending:
    req: Request
    received: float  # perf_counter when the message arrived
    future: asyncio.Future
    queued: float = field(default_factory=time.perf_counter)
    stream: str = "0"  # the connection it came on: a reusing policy keeps one WAM prior per connection


class _Batcher:
    """Owns the policy: runs queued requests on one worker thread, as batches when the policy can."""

    def __init__(self, policy, spec: ObsSpec, max_batch: int):
        self.policy, self.spec, self.max_batch = policy, spec, max_batch
        self.queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self.executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="worldpilot-infer")
        self.stats = {"requests": 0, "batches": 0, "max_batch_seen": 0, "policy_errors": 0}

    async def submit(self, req: Request, received: float, stream: str = "0") -> dict:
        fut = asyncio.get_running_loop().create_future()
        await self.queue.put(_Pending(req, received, fut, stream=stream))
        return await fut

    async def run(self):
        loop = asyncio.get_running_loop()
        while True:
            items = [await self.queue.get()]
            while len(items) < self.max_batch and not self.queue.empty():
                items.append(self.queue.get_nowait())
            started = time.perf_counter()
            try:
                outs = await loop.run_in_executor(self.executor, self._infer, [p.req for p in items],
                                                  [p.stream for p in items])
            except Exception as err:  # e.g. policy.reset() raised: fail this batch, keep serving
                log.exception("batch of %d failed", len(items))
                outs = [RequestError("policy", "policy_error", f"{type(err).__name__}: {err}")] * len(items)
            self.stats["batches"] += 1
            self.stats["requests"] += len(items)
            self.stats["max_batch_seen"] = max(self.stats["max_batch_seen"], len(items))
            for p, out in zip(items, outs):
                if p.future.done():  # the handler went away
                    continue
                if isinstance(out, RequestError):
                    p.future.set_exception(out)
                else:
                    out["server_timing"].update(queue_ms=1e3 * (started - p.queued), batch_size=len(items))
                    p.future.set_result(out)

    def _infer(self, reqs: list[Request], streams: list[str] | None = None) -> list:
        """Worker thread. One reply (or RequestError) per request. Requests that bring their own noise and those
        that do not run as separate batches, so the latter draw from the policy's own seeded generator exactly
        as in-process calls do. A batch that fails is rerun one by one, so a request that breaks the policy
        fails alone. `streams`: each request's connection, handed to a policy that reuses priors per stream."""
        streams = streams or ["0"] * len(reqs)
        for r in reqs:
            if r.reset:
                self.policy.reset()
        outs: list = [None] * len(reqs)
        for group in ([i for i, r in enumerate(reqs) if r.noise is None],
                      [i for i, r in enumerate(reqs) if r.noise is not None]):
            if not group:
                continue
            noise = None if reqs[group[0]].noise is None else np.stack([reqs[i].noise for i in group])
            if len(group) > 1:
                try:
                    outs_group = self.policy.infer_batch([reqs[i].obs for i in group], noise=noise,
                                                         streams=[streams[i] for i in group])
                    for i, out in zip(group, outs_group, strict=True):
                        outs[i] = self._reply(out)
                    continue
                except Exception:  # isolate the culprit below
                    log.warning("infer_batch of %d failed; rerunning one by one", len(group), exc_info=True)
            for j, i in enumerate(group):
                outs[i] = self._infer_one(reqs[i].obs, None if noise is None else noise[j], streams[i])
        return outs

    def _infer_one(self, obs: dict, noise: np.ndarray | None, stream: str = "0"):
        try:
            return self._reply(self.policy.infer(obs, noise=noise, stream=stream))
        except Exception as err:  # reported to the client; the server goes on
            self.stats["policy_errors"] += 1
            log.warning("policy.infer failed", exc_info=True)
            return RequestError(str(getattr(err, "field", None) or "policy"), "policy_error",
                                f"{type(err).__name__}: {err}")

    def _reply(self, out: dict) -> dict:
        actions = np.asarray(out["actions"], dtype=np.float32)
        want = (self.spec.action_horizon, self.spec.action_dim)
        if actions.shape != want:
            raise ValueError(f"policy returned actions of shape {actions.shape}, metadata says {want}")
        t = out.get("timing", {})
        timing = {k: float(t[k]) for k in ("wam_ms", "vla_ms", "total_ms") if k in t}
        timing["infer_ms"] = timing.pop("total_ms", float("nan"))
        reply = {"actions": actions, "server_timing": timing}
        if isinstance(out.get("prior"), dict):  # whether the WAM ran for this reply, and its prior's age
            reply["prior"] = {"queried": bool(out["prior"].get("queried")), "age": int(out["prior"].get("age", 0))}
        return reply


@dataclass(frozen=True)
class ServeRun:
    """One `worldpilot serve` run; its flags are derived from these fields (worldpilot/settings.py). From Python:
    `run(ServeRun(checkpoint=..., port=...))`, or `PolicyServer(policy, ...)`."""

    checkpoint: str = setting(None, "training run directory (Policy.from_checkpoint)", kind=str, required=True)
    wam: str | None = setting(None, f"the WAM, if the checkpoint does not name one: {WAM_HELP}", kind=wam_ref)
    host: str = setting("127.0.0.1", "address to bind (0.0.0.0 for all interfaces)")
    port: int = setting(8000, "TCP port (0 = any free port)")
    api_key: str | None = setting(None, "require 'Authorization: Api-Key KEY' in the handshake; or set "
                                        "$WORLDPILOT_API_KEY", kind=str)
    max_message_bytes: int = setting(DEFAULT_MAX_MESSAGE_BYTES, "largest request answered; bigger ones get an error "
                                                                "reply")
    max_batch: int = setting(8, "most queued requests run as one infer_batch")
    request_keys: str | None = setting(None, "take another client's key names: openpi-libero (openpi's LIBERO example "
                                             "client: observation/image and observation/wrist_image onto the "
                                             "policy's first and second camera, observation/state onto state; prompt "
                                             "is ours already), or KEY=FIELD,... (docs/serve.md)", kind=str,
                                       metavar="MAP")
    error_mode: str = setting("worldpilot", "worldpilot: an error is a msgpack map {'error': {field, code, message}}; "
                                            "openpi: a text frame, which openpi's client raises as an exception (the "
                                            "connection stays open)", choices=ERROR_MODES)
    device: str = setting("cpu", "torch device for the policy (cpu, cuda, cuda:1, auto)")
    threads: int = setting(0, "torch CPU threads (0: torch's default)")
    prior: PriorPlan = field(default_factory=PriorPlan)  # how the policy gets its WAM priors (--prior-every, ...)
    prior_async: bool = setting(False, "run the WAM beside the policy: each request uses its connection's freshest "
                                       "finished prior and starts the next (a connection's first request waits); "
                                       "latency is the VLA's")


_D = ServeRun()  # the defaults `PolicyServer` takes


class PolicyServer:
    """Serves `policy` (a `BatchPolicy`: `metadata`, `infer`, `infer_batch`, `reset`) on host:port.

    In a program: `PolicyServer(policy, port=8000).serve_forever()` (SIGTERM/SIGINT shut it down gracefully).
    In tests: `srv = PolicyServer(policy, port=0).start()` serves from a background thread on a free port
    (`srv.port`); `srv.stop()` shuts it down the same graceful way.
    """

    def __init__(self, policy, host: str = _D.host, port: int = _D.port, api_key: str | None = None, *,
                 max_message_bytes: int = _D.max_message_bytes, max_batch: int = _D.max_batch,
                 drain_timeout_s: float = 30.0, extra_metadata: dict | None = None,
                 request_keys: str | None = None, error_mode: str = _D.error_mode):
        if max_message_bytes < 1 or max_batch < 1:
            raise ValueError("max_message_bytes and max_batch must be >= 1")
        if error_mode not in ERROR_MODES:
            raise ValueError(f"error_mode: expected one of {ERROR_MODES}, found {error_mode!r}")
        self.policy = require_batch_policy(policy, "PolicyServer")
        self.host, self.port, self.api_key = host, port, api_key or None
        self.max_message_bytes, self.max_batch = max_message_bytes, max_batch
        self.drain_timeout_s = drain_timeout_s
        spec = ObsSpec.from_metadata(policy.metadata)  # fails here, not at the first request
        keys = request_key_map(request_keys, spec.camera_names)
        self.spec = dataclasses.replace(spec, request_keys=tuple(keys.items()))
        self.error_mode = error_mode
        self._extra = dict(extra_metadata or {})
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._idle: asyncio.Event | None = None  # set while no request is in flight
        self._thread: threading.Thread | None = None
        self._batcher: _Batcher | None = None
        self._inflight = 0
        self.stats = {"connections": 0, "errors": 0}

    # ---- lifecycle -------------------------------------------------------------------------------------------
    def serve_forever(self) -> None:
        asyncio.run(self.serve(install_signal_handlers=True))

    def start(self, timeout_s: float = 30.0) -> PolicyServer:
        ready, failed = threading.Event(), []

        def main():
            try:
                asyncio.run(self.serve(ready=ready.set))
            except BaseException as err:  # noqa: BLE001 - handed to the starting thread
                failed.append(err)
                ready.set()

        self._thread = threading.Thread(target=main, name="worldpilot-serve", daemon=True)
        self._thread.start()
        if not ready.wait(timeout_s):
            raise TimeoutError(f"policy server did not start within {timeout_s} s")
        if failed:
            raise failed[0]
        return self

    def stop(self, timeout_s: float = 60.0) -> None:
        if self._loop is not None and self._stop_event is not None:
            self._loop.call_soon_threadsafe(self._stop_event.set)
        if self._thread is not None:
            self._thread.join(timeout_s)

    def __enter__(self) -> Self:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    async def serve(self, ready=None, install_signal_handlers: bool = False) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self._batcher = _Batcher(self.policy, self.spec, self.max_batch)
        batcher = asyncio.create_task(self._batcher.run())
        if install_signal_handlers:
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._loop.add_signal_handler(sig, self._stop_event.set)
        # Messages over the limit but under the hard cap get an error reply; past the cap the connection closes (1009).
        hard_cap = max(2 * self.max_message_bytes, self.max_message_bytes + (1 << 20))
        ws_server = await serve(self._handle, self.host, self.port, process_request=self._process_request,
                                compression=None, max_size=hard_cap)
        self.port = ws_server.sockets[0].getsockname()[1]
        log.info("serving %s on ws://%s:%d (batching: %s)", self.policy.metadata.get("preset"), self.host,
                 self.port, self.metadata["batching"])
        if ready:
            ready()
        try:
            await self._stop_event.wait()
            log.info("shutting down: no new connections; answering in-flight requests")
            ws_server.server.close()  # stop accepting; open connections stay
            try:
                await asyncio.wait_for(self._idle.wait(), self.drain_timeout_s)
            except TimeoutError:
                log.warning("drain timed out after %.0f s with %d requests in flight", self.drain_timeout_s,
                            self._inflight)
            ws_server.close(code=websockets.CloseCode.GOING_AWAY, reason="server shutting down")
            await ws_server.wait_closed()
        finally:
            batcher.cancel()
            self._batcher.executor.shutdown(wait=True)
            log.info("server stopped")

    # ---- protocol --------------------------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        meta = dict(self.policy.metadata)
        meta.update(self._extra)
        meta.update(server="worldpilot", protocol_version=PROTOCOL_VERSION, max_message_bytes=self.max_message_bytes,
                    batching="infer_batch" if self.max_batch > 1 and callable(getattr(self.policy, "infer_batch", None))
                    else "queue",
                    max_batch=self.max_batch, error_mode=self.error_mode)
        if self.spec.request_keys:
            meta["request_keys"] = dict(self.spec.request_keys)
        return meta

    def _process_request(self, connection: ServerConnection, request: HttpRequest):
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            given = _api_key(request.headers.get("Authorization", ""))
            if not hmac.compare_digest(given.encode(), self.api_key.encode()):
                log.warning("refused %s: missing or wrong API key", connection.remote_address)
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    async def _handle(self, ws: ServerConnection) -> None:
        self.stats["connections"] += 1
        stream = str(self.stats["connections"])  # this connection's id: its own held WAM prior
        log.info("connection from %s", ws.remote_address)
        try:
            await ws.send(msgpack_numpy.packb(self.metadata))
            while True:
                message = await ws.recv()
                received = time.perf_counter()
                self._inflight += 1
                self._idle.clear()
                try:
                    reply = await self._answer(message, received, stream)
                    if "error" in reply and self.error_mode == "openpi":  # a text frame: openpi's client raises it
                        await ws.send(error_text(reply["error"]))
                    else:
                        await ws.send(msgpack_numpy.packb(reply))
                finally:
                    self._inflight -= 1
                    if self._inflight == 0:
                        self._idle.set()
        except websockets.ConnectionClosed:
            log.info("connection from %s closed", ws.remote_address)
        finally:
            forget = getattr(self.policy, "forget_stream", None)
            if callable(forget):  # its held WAM prior goes with it (run on the policy's own thread)
                await asyncio.get_running_loop().run_in_executor(self._batcher.executor, forget, stream)

    async def _answer(self, message, received: float, stream: str = "0") -> dict:
        try:
            if isinstance(message, str):
                raise RequestError("message", "not_binary", "expected a binary msgpack frame, got a text frame")
            if len(message) > self.max_message_bytes:
                raise RequestError("message", "too_large", f"message is {len(message)} bytes; the limit is "
                                   f"{self.max_message_bytes} (--max-message-bytes)")
            try:
                decoded = msgpack_numpy.unpackb(message, strict=False)
            except Exception as err:  # noqa: BLE001 - any decoder failure means "not msgpack"
                raise RequestError("message", "not_msgpack",
                                   f"not a msgpack message ({type(err).__name__}: {str(err) or 'malformed'})") from None
            reply = await self._batcher.submit(parse_request(decoded, self.spec), received, stream)
        except RequestError as err:
            self.stats["errors"] += 1
            return err.reply()
        reply["server_timing"]["total_ms"] = 1e3 * (time.perf_counter() - received)
        return reply


def error_text(error: dict) -> str:
    """An error reply as the one readable line openpi's client raises (`RuntimeError: Error in inference
    server: ...`); the same words as the light client's ServerError."""
    return str(ServerError(error))


def _api_key(header: str) -> str:
    """The key from `Authorization: Api-Key KEY` (openpi's client) or `Authorization: Bearer KEY`."""
    scheme, _, value = header.strip().partition(" ")
    return value.strip() if scheme.lower() in ("api-key", "bearer") else ""


# ---- command line (ServeRun, above) ----------------------------------------------------------------------------

NESTED = {"prior": PriorPlan}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_fields(parser, ServeRun, NESTED)


def run(args) -> int:
    job = from_args(args, ServeRun, NESTED)  # a parsed command line, or a ServeRun
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if job.threads:
        import torch

        torch.set_num_threads(job.threads)
    from worldpilot.runtime.policy import Policy, resolve_device

    policy = Policy.from_checkpoint(job.checkpoint, wam=job.wam, device=resolve_device(job.device),
                                    plan=dataclasses.replace(job.prior, asynchronous=job.prior_async))
    log.info("%s: meant to replan every %s actions (%s; clients read it from the metadata's 'replan_every'); a "
                "fresh WAM prior every %d decision(s) (%s)", job.checkpoint,
                policy.run_with.get("replan_every", "<unrecorded>"),
                "the checkpoint's record" if "replan_every" in policy.run_with else "a checkpoint from before the "
                "record: the client decides", policy.plan.every,
                "--prior-every" if job.prior.every is not None else "the checkpoint's" if "prior_every" in
                policy.run_with else "the default")
    api_key = job.api_key or os.environ.get("WORLDPILOT_API_KEY")
    server = PolicyServer(policy, job.host, job.port, api_key, max_message_bytes=job.max_message_bytes,
                          max_batch=job.max_batch, request_keys=job.request_keys, error_mode=job.error_mode,
                          extra_metadata={"checkpoint": os.path.basename(os.path.normpath(job.checkpoint))})
    server.serve_forever()
    return 0
