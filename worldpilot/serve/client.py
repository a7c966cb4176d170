"""A light client for `worldpilot serve`: numpy, msgpack and websockets only (no torch, no MuJoCo).

    from worldpilot.serve.client import WebsocketClientPolicy
    policy = WebsocketClientPolicy("ws://127.0.0.1:8000", api_key=None)
    policy.metadata          # action_horizon, action_dim, camera_names, image_size, state_dim, preset, version, ...
    out = policy.infer({"agentview": img, "wrist": img2, "state": state, "instruction": "put the cube in the bowl"})
    out["actions"]           # (K, A) float32; out["server_timing"]: wam_ms, vla_ms, infer_ms, queue_ms, total_ms

An error reply raises `ServerError` (its `.field` names the bad field) and leaves the connection usable.
A dropped connection is reopened with exponential backoff and the request sent once more; a reply that does not
come within `request_timeout_s` raises `TimeoutError` (the connection is closed, nothing is resent). One client per
thread; for one action per control step wrap it in `worldpilot.runtime.broker.ActionChunkBroker`.
"""

from __future__ import annotations

import logging
import time
from typing import Self

import websockets
from websockets.sync.client import ClientConnection, connect

from worldpilot import msgpack_numpy
from worldpilot.serve.protocol import ServerError

__all__ = ["ServerError", "WebsocketClientPolicy"]
log = logging.getLogger("worldpilot.serve.client")


class WebsocketClientPolicy:
    """The Policy interface (`infer`, `reset`, `metadata`) over a websocket to a `worldpilot serve` server."""

    def __init__(self, uri: str = "ws://127.0.0.1:8000", api_key: str | None = None, *,
                 connect_timeout_s: float = 30.0, request_timeout_s: float | None = None,
                 max_backoff_s: float = 5.0, retries: int = 1):
        self.uri = uri if uri.startswith(("ws://", "wss://")) else f"ws://{uri}"
        self.api_key = api_key
        self.connect_timeout_s, self.request_timeout_s = connect_timeout_s, request_timeout_s
        self.max_backoff_s, self.retries = max_backoff_s, retries
        self._ws: ClientConnection | None = None
        self._metadata: dict = {}
        self._reset_pending = False
        self._connect()

    @property
    def metadata(self) -> dict:
        return self._metadata

    def get_server_metadata(self) -> dict:  # openpi's name
        return self._metadata

    def _connect(self) -> None:
        """Open the connection and read the metadata, retrying refused connections with backoff."""
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        deadline, delay = time.monotonic() + self.connect_timeout_s, 0.05
        while True:
            try:
                ws = connect(self.uri, compression=None, max_size=None, additional_headers=headers, legacy=True,
                             open_timeout=max(1.0, self.connect_timeout_s))
                self._metadata = _decode(ws.recv(timeout=self.connect_timeout_s))
                self._ws = ws
                return
            except websockets.InvalidStatus as err:
                if err.response.status_code in (401, 403):
                    raise PermissionError(f"{self.uri} refused the connection: missing or wrong API key "
                                          f"(HTTP {err.response.status_code})") from None
                if err.response.status_code != 503:  # 503: the server is shutting down or starting
                    raise
                last = err
            except (OSError, TimeoutError, websockets.ConnectionClosed) as err:
                last = err
            if time.monotonic() + delay > deadline:
                raise ConnectionError(f"no policy server at {self.uri} after {self.connect_timeout_s:.0f} s "
                                      f"({type(last).__name__}: {last})")
            log.info("waiting for policy server at %s (%s)", self.uri, type(last).__name__)
            time.sleep(delay)
            delay = min(2 * delay, self.max_backoff_s)

    def infer(self, obs: dict) -> dict:
        """One observation in, `{"actions": (K, A) float32, "server_timing": {...}}` out."""
        if self._reset_pending:
            obs = {**obs, "reset": True}
        data = msgpack_numpy.packb(obs)
        for attempt in range(self.retries + 1):
            if self._ws is None:
                self._connect()
            try:
                self._ws.send(data)
                reply = _decode(self._ws.recv(timeout=self.request_timeout_s))
                break
            except TimeoutError:  # a stalled server would stall a resent request too; a late reply must not
                self._drop()      # answer the next request, so the connection goes
                raise TimeoutError(f"no reply from {self.uri} within {self.request_timeout_s:g} s") from None
            except (websockets.ConnectionClosed, OSError) as err:
                self._drop()
                if attempt == self.retries:
                    raise ConnectionError(f"lost the connection to {self.uri}: {err}") from err
                log.warning("connection to %s lost (%s); reconnecting", self.uri, err)
        if "error" in reply:
            raise ServerError(reply["error"])
        self._reset_pending = False
        return reply

    def reset(self) -> None:
        """Start a new episode: the next request carries `reset: true`, so the server resets the policy."""
        self._reset_pending = True

    def _drop(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def close(self) -> None:
        self._drop()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _decode(message) -> dict:
    if isinstance(message, str):  # an openpi-style server sends a traceback as text
        raise ServerError({"field": "message", "code": "text_reply", "message": message})
    return msgpack_numpy.unpackb(message)
