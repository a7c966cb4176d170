"""`worldpilot serve-wam`: a WAM behind a websocket + msgpack server, so a policy in another process (eval's
workers, `worldpilot serve`, `precompute`, `train --online-wam`) steers by it with `--wam ws://HOST:PORT`.

    worldpilot serve-wam --wam worldpilot/pretrained/tabletop_wam_v4 --port 8100
    worldpilot eval --checkpoint RUN --wam ws://127.0.0.1:8100 --out EVAL

The protocol (handshake, requests, replies) is in worldpilot/wam/remote.py, the client's side. Requests run one at
a time on one worker thread (the WAM is not shared between threads); each connection waits for its reply.
`GET /healthz` answers 200. SIGTERM stops accepting connections, answers what is in flight, then closes.
A bad request gets an error reply naming its field and the connection stays open.

`--protocol cosmos-bridge` speaks the release's Cosmos protocol instead (serve/cosmos_bridge_server.py: the WAM
stands in for the authors' Cosmos server; clients use `--wam cosmos-bridge://HOST:PORT?pool=P&stats=PATH`).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import http
import logging
import signal
import threading
from dataclasses import dataclass

import numpy as np
import torch
import websockets
from websockets.asyncio.server import serve

from worldpilot import msgpack_numpy
from worldpilot.errors import UserError
from worldpilot.serve.protocol import RequestError
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.types import Observation, ShapeError
from worldpilot.wam.common import is_remote, wam_ref
from worldpilot.wam.remote import CONFIG_KEYS, PROTOCOL_VERSION, prior_to_reply

log = logging.getLogger("worldpilot.serve_wam")
OPS = ("predict", "decode")


def handshake(wam, settings: dict | None = None) -> dict:
    """What a client learns on connect (remote.py's docstring)."""
    cfg = wam.cfg
    with_actions = not cfg.action_free
    return {"server": "worldpilot-wam", "protocol_version": PROTOCOL_VERSION, "hash": wam.hash,
            "kind": getattr(wam, "kind", "vae"), "config": {k: getattr(cfg, k) for k in CONFIG_KEYS},
            "noise_dim": {"actions": wam.noise_dim(with_actions), "no_actions": wam.noise_dim(False)},
            "settings": settings or {}}


def _array(msg: dict, name: str, dtype, ndim: int, required: bool = True):
    if name not in msg or msg[name] is None:
        if required:
            raise RequestError(name, "missing", f"missing {name!r}")
        return None
    x = msg[name]
    if not isinstance(x, np.ndarray):
        raise RequestError(name, "bad_type", f"expected an ndarray, found {type(x).__name__}")
    if x.dtype != dtype:
        raise RequestError(name, "bad_dtype", f"expected {np.dtype(dtype)}, found {x.dtype}")
    if x.ndim != ndim:
        raise RequestError(name, "bad_shape", f"expected {ndim} dimensions, found shape {x.shape}")
    return torch.from_numpy(np.array(x))


def _int(msg: dict, name: str, default=None):
    v = msg.get(name, default)
    if v is None:
        return None
    if isinstance(v, np.integer):
        v = int(v)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise RequestError(name, "bad_type", f"expected an int >= 1, found {v!r:.40}")
    return v


def answer(wam, msg) -> dict:
    """One request -> its reply (an error reply for a bad request or a WAM that raised)."""
    try:
        if not isinstance(msg, dict):
            raise RequestError("message", "bad_message", f"expected a msgpack map, found {type(msg).__name__}")
        msg = {(k.decode() if isinstance(k, bytes) else k): v for k, v in msg.items()}
        op = msg.get("op")
        if op not in OPS:
            raise RequestError("op", "unknown_op", f"expected one of {list(OPS)}, found {op!r:.40}")
        if op == "decode":
            with torch.no_grad():
                return {"image": wam.decode(_array(msg, "latent", np.float32, 3)).cpu().numpy().astype(np.uint8)}
        images = _array(msg, "images", np.uint8, 5)
        text = msg.get("instruction")
        if not isinstance(text, list) or not all(isinstance(s, str) for s in text):
            raise RequestError("instruction", "bad_type", "expected a list of strings, one per image batch row")
        noise = _array(msg, "noise", np.float32, 2, required=False)
        try:
            obs = Observation(images, text, _array(msg, "state", np.float32, 2, False),
                              proprio=_array(msg, "proprio", np.float32, 2, False))
        except ShapeError as err:
            raise RequestError("images", "bad_shape", str(err)) from None
        with torch.no_grad():
            prior = wam.predict(obs, steps=_int(msg, "steps", 5), latent_step=_int(msg, "latent_step", 5),
                                noise=noise, decode=bool(msg.get("decode", False)), stop_step=_int(msg, "stop_step"))
        return prior_to_reply(prior)
    except RequestError as err:
        return err.reply()
    except Exception as err:  # noqa: BLE001 - the WAM raised: tell the client, keep serving
        log.warning("the WAM failed on a request", exc_info=True)
        return {"error": {"field": "wam", "code": "wam_error", "message": f"{type(err).__name__}: {err}"}}


@dataclass(frozen=True)
class WamServeRun:
    """One `worldpilot serve-wam` run; its flags are derived from these fields (worldpilot/settings.py)."""

    wam: str = setting(None, "the WAM to serve: a WAM directory (`worldpilot train-wam`, or a shipped one)",
                       kind=wam_ref, required=True)
    host: str = setting("127.0.0.1", "address to bind (0.0.0.0 for all interfaces)")
    port: int = setting(8100, "TCP port (0 = any free port, printed at start)")
    device: str = setting("cpu", "where the WAM runs: cpu, cuda, cuda:N or auto")
    threads: int = setting(0, "torch CPU threads (0: torch's default)")
    protocol: str = setting("worldpilot", "the wire protocol: worldpilot (protocol 1, clients --wam ws://HOST:PORT) or "
                            "cosmos-bridge (the release's Cosmos server's, clients --wam cosmos-bridge://HOST:PORT)",
                            choices=("worldpilot", "cosmos-bridge"))
    stats: str | None = setting(None, "--protocol cosmos-bridge: the action statistics JSON (7 dimensions) that "
                                "express the trajectory in Cosmos's [-1, 1] units", kind=str)


_D = WamServeRun()  # the defaults `WamServer` takes


class WamServer:
    """Serves `wam` (a loaded WAM) on host:port; `start()`/`stop()` for tests, `serve_forever()` for the CLI."""

    def __init__(self, wam, host: str = _D.host, port: int = _D.port, settings: dict | None = None,
                 protocol=None):
        """protocol: None for protocol 1, or an object with `hello`, `answer(msg)`, `error_reply(RequestError)` and
        `describe(host, port)` (serve/cosmos_bridge_server.py's BridgeProtocol)."""
        self.wam, self.host, self.port, self.protocol = wam, host, port, protocol
        self.hello = handshake(wam, settings) if protocol is None else protocol.hello
        self.stats = {"connections": 0, "requests": 0}
        self._loop = self._stop = self._thread = None

    def serve_forever(self) -> None:
        asyncio.run(self.serve(install_signal_handlers=True))

    def start(self, timeout_s: float = 30.0) -> WamServer:
        ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self.serve(ready.set)), daemon=True,
                                        name="worldpilot-serve-wam")
        self._thread.start()
        if not ready.wait(timeout_s):
            raise TimeoutError(f"WAM server did not start within {timeout_s} s")
        return self

    def stop(self, timeout_s: float = 30.0) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _answer(self, msg) -> dict:
        return answer(self.wam, msg) if self.protocol is None else self.protocol.answer(msg)

    def _error(self, err: RequestError) -> dict:
        return err.reply() if self.protocol is None else self.protocol.error_reply(err)

    async def serve(self, ready=None, install_signal_handlers: bool = False) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="worldpilot-wam")
        if install_signal_handlers:
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._loop.add_signal_handler(sig, self._stop.set)

        def health(connection, request):
            if request.path.split("?")[0] == "/healthz":
                return connection.respond(http.HTTPStatus.OK, "OK\n")
            return None

        async def handle(ws):
            self.stats["connections"] += 1
            try:
                await ws.send(msgpack_numpy.packb(self.hello))
                async for message in ws:
                    if isinstance(message, str):
                        reply = self._error(RequestError("message", "not_binary", "expected a binary msgpack frame"))
                    else:
                        try:
                            decoded = msgpack_numpy.unpackb(message)
                        except Exception as err:  # noqa: BLE001
                            reply = self._error(RequestError("message", "not_msgpack", f"{type(err).__name__}: {err}"))
                        else:
                            reply = await self._loop.run_in_executor(executor, self._answer, decoded)
                    self.stats["requests"] += 1
                    await ws.send(msgpack_numpy.packb(reply))
            except websockets.ConnectionClosed:
                pass

        server = await serve(handle, self.host, self.port, process_request=health, compression=None, max_size=None)
        self.port = server.sockets[0].getsockname()[1]
        if self.protocol is None:
            log.info("serving WAM %s (%s) on ws://%s:%d", self.hello["hash"][:12], self.hello["kind"], self.host,
                     self.port)
        else:
            log.info("serving %s", self.protocol.describe(self.host, self.port))
        if ready:
            ready()
        try:
            await self._stop.wait()
            server.close()  # no new connections; open ones closed with 1001 once their request is answered
            await server.wait_closed()
        finally:
            executor.shutdown(wait=True)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, WamServeRun)


def run(args) -> int:
    job = from_args(args, WamServeRun)  # a parsed command line, or a WamServeRun
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from worldpilot.runtime.policy import resolve_device
    from worldpilot.wam.tiny_wam import load_wam

    if job.threads:
        torch.set_num_threads(job.threads)
    if is_remote(job.wam):
        raise UserError("serve-wam --wam: expected a WAM directory, found a server address (serve that one)")
    wam = load_wam(job.wam, device=resolve_device(job.device))
    protocol = None
    if job.protocol == "cosmos-bridge":
        from worldpilot.serve.cosmos_bridge_server import BridgeProtocol
        from worldpilot.wam.cosmos_bridge import load_action_stats

        stats = None if job.stats is None else load_action_stats(job.stats, 7, "serve-wam --stats")
        try:
            protocol = BridgeProtocol(wam, stats)
        except ValueError as err:
            raise UserError(str(err)) from None
    WamServer(wam, job.host, job.port, settings={"wam": str(job.wam)}, protocol=protocol).serve_forever()
    return 0
