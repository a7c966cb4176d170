"""A WAM in another process: `RemoteWam(uri)` stands in for a loaded WAM, over the `worldpilot serve-wam` transport
(websocket + msgpack, the same wire as `worldpilot serve`; docs/wam.md, "A WAM in another process").

Every command that takes `--wam DIR` takes `--wam ws://HOST:PORT` too: `load_wam` returns a `RemoteWam` for a
ws:// or wss:// address. A WAM that needs its own Python, torch and transformers (Cosmos Policy) runs in its own
process behind a server that speaks this protocol; the authors' Cosmos server speaks their own, which
`cosmos-bridge://HOST:PORT` reads (wam/cosmos_bridge.py).

The protocol, version 1. On connect the server sends one msgpack map, the handshake:

    server "worldpilot-wam", protocol_version 1, hash (the WAM's identity: a cache records it), kind,
    config {num_views, image_size, num_tokens, token_dim, traj_len, action_dim, action_free, num_steps},
    noise_dim {"actions": n, "no_actions": n'} (the width of `noise` a request carries), settings (free-form)

then answers each request map with a reply map:

    {"op": "predict", "images": (B, V, H, W, 3) uint8, "instruction": [B str], "state": (B, S) float32 | absent
     (raw robot units), "proprio": as state | absent, "noise": (B, n) float32 | absent, "steps", "latent_step",
     "stop_step": int | absent, "decode": bool}
        -> {"latent": (B, Nz, Cz) float32, "trajectory": (B, Tw, Aw) float32 | absent (raw robot units),
            "trajectory_mask": (B, Tw) bool | absent, "image": (B, Vf, H, W, 3) uint8 | absent}
    {"op": "decode", "latent": (B, Nz, Cz) float32} -> {"image": (B, Vf, H, W, 3) uint8}
    any error -> {"error": {"field", "code", "message"}}

A reply that does not come within `timeout_s` (default 120 s; `?timeout=S` in the address, or
$WORLDPILOT_WAM_TIMEOUT_S), a closed connection or an error reply raises `WamServerError`, one line naming the
address: an evaluation stops there, keeping its finished episodes, and resumes when it is run again.
"""

from __future__ import annotations

import os
import threading
from types import SimpleNamespace
from urllib.parse import parse_qs, urlsplit, urlunsplit

import numpy as np
import torch

from worldpilot import msgpack_numpy
from worldpilot.errors import UserError
from worldpilot.types import Observation, WamPrior
from worldpilot.wam.common import noise_seed

PROTOCOL_VERSION = 1
DEFAULT_TIMEOUT_S = 120.0
CONFIG_KEYS = ("num_views", "image_size", "num_tokens", "token_dim", "traj_len", "action_dim", "action_free",
               "num_steps")


class WamServerError(UserError, RuntimeError):
    """The WAM server could not be reached, stalled, closed the connection or refused a request."""


def _parse(uri: str) -> tuple[str, float]:
    parts = urlsplit(uri)
    query = parse_qs(parts.query)
    timeout = float(os.environ.get("WORLDPILOT_WAM_TIMEOUT_S", DEFAULT_TIMEOUT_S))
    if "timeout" in query:
        try:
            timeout = float(query["timeout"][0])
        except ValueError:
            raise WamServerError(f"--wam {uri}: ?timeout= expects seconds, found {query['timeout'][0]!r}") from None
    if timeout <= 0:
        raise WamServerError(f"--wam {uri}: the timeout must be > 0 s, found {timeout}")
    return urlunsplit((parts.scheme, parts.netloc, parts.path, "", "")), timeout


class RemoteWam:
    """The WAM interface `Policy`, `precompute` and training use (`predict`, `decode`, `noise_dim`,
    `indexed_noise`, `cfg`, `hash`, `kind`), answered by a WAM server. One connection, opened on first use and
    reopened in each process that uses it (eval's workers each open their own)."""

    def __init__(self, uri: str, timeout_s: float | None = None, connect_timeout_s: float = 30.0):
        self.uri, parsed_timeout = _parse(uri)
        self.timeout_s = parsed_timeout if timeout_s is None else float(timeout_s)
        self.connect_timeout_s = connect_timeout_s
        self._ws, self._pid, self._lock = None, None, threading.Lock()
        hello = self._connect()
        if hello.get("server") != "worldpilot-wam" or hello.get("protocol_version") != PROTOCOL_VERSION:
            raise WamServerError(f"--wam {self.uri}: not a WAM server of protocol {PROTOCOL_VERSION} (its handshake "
                                 f"says server={hello.get('server')!r}, protocol_version={hello.get('protocol_version')!r})"
                                 + ("; it is the release's Cosmos server: give it as cosmos-bridge://HOST:PORT"
                                    if hello.get("env") == "cosmos_advisor" else ""))
        missing = [k for k in ("hash", "kind", "config", "noise_dim") if k not in hello]
        cfg_missing = [k for k in CONFIG_KEYS if k not in hello.get("config", {})]
        if missing or cfg_missing:
            raise WamServerError(f"--wam {self.uri}: the handshake lacks {missing + ['config.' + k for k in cfg_missing]}")
        self.handshake = hello
        self.hash, self.kind = str(hello["hash"]), str(hello["kind"])
        self.cfg = SimpleNamespace(**{k: hello["config"][k] for k in CONFIG_KEYS})
        self.settings = hello.get("settings", {})

    # ---- transport ---------------------------------------------------------------------------------------------
    def _connect(self) -> dict:
        from websockets.sync.client import connect

        try:
            self._ws = connect(self.uri, compression=None, max_size=None, open_timeout=self.connect_timeout_s,
                               legacy=True)
            hello = msgpack_numpy.unpackb(self._ws.recv(timeout=self.connect_timeout_s))
        except TimeoutError:
            raise WamServerError(f"--wam {self.uri}: no handshake within {self.connect_timeout_s:g} s") from None
        except Exception as err:  # noqa: BLE001 - refused, unreachable, closed during the handshake
            raise WamServerError(f"--wam {self.uri}: cannot connect to the WAM server ({type(err).__name__}: "
                                 f"{err}); start it with `worldpilot serve-wam --wam DIR --port PORT`") from None
        self._pid = os.getpid()
        return hello

    def _call(self, request: dict) -> dict:
        import websockets

        with self._lock:
            if self._ws is None or self._pid != os.getpid():  # a forked or spawned worker opens its own
                self._connect()
            try:
                self._ws.send(msgpack_numpy.packb(request))
                reply = msgpack_numpy.unpackb(self._ws.recv(timeout=self.timeout_s))
            except TimeoutError:
                self._drop()
                raise WamServerError(f"--wam {self.uri}: no reply within {self.timeout_s:g} s (the WAM server "
                                     "stalled; set ?timeout=S in the address for a slower WAM)") from None
            except websockets.ConnectionClosed as err:
                self._drop()
                raise WamServerError(f"--wam {self.uri}: the WAM server closed the connection ({err}); restart "
                                     "it and run the same command again (finished work is kept)") from None
        if not isinstance(reply, dict):
            raise WamServerError(f"--wam {self.uri}: expected a reply map, found {type(reply).__name__}")
        if "error" in reply:
            e = reply["error"]
            raise WamServerError(f"--wam {self.uri} refused the request (field {e.get('field')!r}): "
                                 f"[{e.get('code')}] {e.get('message')}")
        return reply

    def _drop(self) -> None:
        try:
            self._ws.close()
        except Exception:  # noqa: BLE001 - already broken
            pass
        self._ws = None

    def close(self) -> None:
        if self._ws is not None:
            self._drop()

    def __getstate__(self):  # picklable: a worker reconnects
        return {k: v for k, v in self.__dict__.items() if k not in ("_ws", "_lock")}

    def __setstate__(self, state):
        self.__dict__.update(state, _ws=None, _lock=threading.Lock())

    # ---- the WAM interface ---------------------------------------------------------------------------------------
    def to(self, device) -> RemoteWam:  # the WAM runs where its server runs; replies come to the caller's device
        return self

    def eval(self) -> RemoteWam:
        return self

    def requires_grad_(self, flag: bool = True) -> RemoteWam:
        return self

    def noise_dim(self, with_actions: bool | None = None) -> int:
        with_actions = not self.cfg.action_free if with_actions is None else with_actions
        return int(self.handshake["noise_dim"]["actions" if with_actions else "no_actions"])

    def indexed_noise(self, indices, seed: int, with_actions: bool | None = None) -> torch.Tensor:
        """As the in-process WAMs draw it: each row from a generator seeded by (seed, frame index)."""
        n = self.noise_dim(with_actions)
        return torch.stack([torch.randn(n, generator=torch.Generator().manual_seed(noise_seed(seed, i)))
                            for i in indices])

    @torch.no_grad()
    def predict(self, obs: Observation, steps: int = 5, latent_step: int = 5, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None, decode: bool = False, stop_step: int | None = None) -> WamPrior:
        dev = obs.images.device
        if noise is None:  # drawn here as the in-process WAMs draw it
            noise = torch.randn(obs.batch_size, self.noise_dim(), generator=generator)
        req = {"op": "predict", "images": obs.images.cpu().numpy(), "instruction": list(obs.instruction),
               "noise": noise.float().cpu().numpy(), "steps": int(steps), "latent_step": int(latent_step),
               "decode": bool(decode)}
        for name in ("state", "proprio"):
            t = getattr(obs, name)
            if t is not None:
                req[name] = t.float().cpu().numpy()
        if stop_step is not None:
            req["stop_step"] = int(stop_step)
        return prior_from_reply(self._call(req), dev, self.uri)

    @torch.no_grad()
    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        reply = self._call({"op": "decode", "latent": latent.float().cpu().numpy()})
        return torch.from_numpy(_array(reply, "image", np.uint8, self.uri)).to(latent.device)


def _array(reply: dict, name: str, dtype, uri: str) -> np.ndarray:
    x = reply[name]
    if not isinstance(x, np.ndarray) or x.dtype != dtype:
        raise WamServerError(f"--wam {uri}: reply field {name!r}: expected a {np.dtype(dtype)} array, found "
                             f"{getattr(x, 'dtype', type(x).__name__)}")
    return np.array(x)  # writable


def prior_from_reply(reply: dict, device, uri: str = "the WAM server") -> WamPrior:
    """A reply map -> WamPrior on `device` (its shapes checked by WamPrior itself)."""
    fields = {}
    for name, dtype in (("latent", np.float32), ("trajectory", np.float32), ("trajectory_mask", np.bool_),
                        ("image", np.uint8)):
        if reply.get(name) is not None:
            fields[name] = torch.from_numpy(_array(reply, name, dtype, uri)).to(device)
    return WamPrior(**fields)


def prior_to_reply(prior: WamPrior) -> dict:
    """The inverse of `prior_from_reply` (the server's side)."""
    out = {}
    for name in ("latent", "trajectory", "trajectory_mask", "image"):
        t = getattr(prior, name)
        if t is not None:
            out[name] = t.detach().cpu().numpy().astype(np.float32 if name in ("latent", "trajectory") else
                                                         np.bool_ if name == "trajectory_mask" else np.uint8)
    return out
