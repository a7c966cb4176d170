"""`worldpilot serve-wam --protocol cosmos-bridge`: one of our WAMs standing in for the release's Cosmos server.

It speaks the release's `cosmos_bridge` protocol (worldpilot/wam/cosmos_bridge.py has it in full), so whatever talks
to the authors' server (`--wam cosmos-bridge://HOST:PORT`, their own client) can be run and tested against one of
our WAMs on a CPU:

    worldpilot serve-wam --protocol cosmos-bridge --wam DIR --stats STATS.json --port 8002
    worldpilot eval --checkpoint RUN --wam "cosmos-bridge://127.0.0.1:8002?pool=P&stats=STATS.json" --out EVAL

(the server prints the address with its P). What it does with one infer request, the client's conversions undone:
both images resized to the WAM's image size (flipped upside down first when `flip_images`, as Cosmos does), the
views in the WAM's order [primary, wrist]; the state = the first S of the 9 `proprio` values (zeros when None);
the WAM run with its own number of denoising steps (`cfg.num_steps`, the latent read at the last) on a fixed noise
draw (seed 0, the same for every request: Cosmos samples deterministically too). The reply: the latent tokens laid
on Cosmos's (2, 16, 28, 28) [wrist, primary] grid (`release_from_tokens`: a WAM of 2 g^2 tokens, g dividing 28, of
<= 16 channels, zero-padded; the client gets them back exactly with `?pool=28/g`); the trajectory normalized to
[-1, 1] with the statistics' first Aw dimensions, cropped or padded (last step repeated) to 16 steps, dimensions
past Aw at 0; `future_primary`/`future_wrist` the release's placeholder (an empty (1,) uint8 array); `value` 0.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from worldpilot.serve.protocol import RequestError
from worldpilot.types import Observation
from worldpilot.wam import cosmos_bridge as cb
from worldpilot.wam.cosmos_bridge import ActionStats

log = logging.getLogger("worldpilot.serve_wam")
CHUNK, ACTION_DIM = 16, 7  # the release's LIBERO shapes


class BridgeProtocol:
    """What `WamServer` asks of a protocol: `hello` (sent on connect), `answer(msg)`, `error_reply(RequestError)`,
    `describe(host, port)` (the start-up log line)."""

    def __init__(self, wam, stats: ActionStats | None, seed: int = 0):
        cfg = wam.cfg
        self.wam, self.stats, self.seed = wam, stats, seed
        self.hello = {"env": cb.ENV, "chunk_size": CHUNK, "action_dim": ACTION_DIM}
        n, c, v = cfg.num_tokens, cfg.token_dim, cfg.num_views
        g = int(round((n / 2) ** 0.5))
        if v != 2 or 2 * g * g != n or cb.LATENT_GRID % g or c > 16:
            raise ValueError(f"serve-wam --protocol {cb.SCHEME}: the WAM's latent must lie on Cosmos's 2 x 28 x 28 grid "
                             f"of 16 channels: two views of g x g tokens, g dividing 28, <= 16 channels; this WAM has "
                             f"{v} views, {n} tokens of {c}")
        if not cfg.action_free:
            if stats is None:
                raise ValueError(f"serve-wam --protocol {cb.SCHEME}: --stats PATH (the action statistics, "
                                 f"{ACTION_DIM} dimensions) is needed to send the trajectory in [-1, 1]")
            if cfg.action_dim > ACTION_DIM or cfg.traj_len < 1:
                raise ValueError(f"serve-wam --protocol {cb.SCHEME}: the WAM's actions are {cfg.action_dim} wide; "
                                 f"Cosmos's chunk holds {ACTION_DIM}")
        self.pool = cb.LATENT_GRID // g
        self.state_dim = int(getattr(cfg, "state_dim", 0) or 0)

    def describe(self, host: str, port: int) -> str:
        return (f"WAM {str(self.wam.hash)[:12]} as the release's Cosmos server ({cb.SCHEME}) on ws://{host}:{port}; "
                f"clients: --wam '{cb.SCHEME}://{host}:{port}?pool={self.pool}&stats=STATS.json'")

    def error_reply(self, err: RequestError) -> dict:
        return {"status": "error", "type": "error",
                "error": {"field": err.field, "code": err.code, "message": f"{err.field}: {err.message}"}}

    def answer(self, msg) -> dict:
        """One request -> its reply (an error reply for a bad request or a WAM that raised)."""
        try:
            if not isinstance(msg, dict):
                raise RequestError("message", "bad_message", f"expected a msgpack map, found {type(msg).__name__}")
            msg = {(k.decode() if isinstance(k, bytes) else k): v for k, v in msg.items()}
            if msg.get("type") == "ping":
                return {"status": "ok", "type": "ping"}
            if msg.get("type") != "infer":
                raise RequestError("type", "unknown_type", f"expected 'infer' or 'ping', found {msg.get('type')!r:.40}")
            return self._infer(msg)
        except RequestError as err:
            return self.error_reply(err)
        except Exception as err:  # noqa: BLE001 - the WAM raised: tell the client, keep serving
            log.warning("the WAM failed on a request", exc_info=True)
            return self.error_reply(RequestError("wam", "wam_error", f"{type(err).__name__}: {err}"))

    def _observation(self, msg: dict) -> Observation:
        side = self.wam.cfg.image_size
        views = []
        for name in ("primary", "wrist"):
            x = msg.get(name)
            if not isinstance(x, np.ndarray) or x.dtype != np.uint8 or x.ndim != 3 or x.shape[2] != 3:
                found = f"{x.dtype} {x.shape}" if isinstance(x, np.ndarray) else type(x).__name__
                raise RequestError(name, "bad_image", f"expected a uint8 (H, W, 3) array, found {found}")
            views.append(cb.resize_image(np.flipud(x) if msg.get("flip_images") else x, side))
        lang = msg.get("lang")
        if not isinstance(lang, str):
            raise RequestError("lang", "bad_type", f"expected a string, found {type(lang).__name__}")
        p = msg.get("proprio")
        p = np.zeros(cb.PROPRIO_DIM, np.float32) if p is None else np.asarray(p, np.float32).reshape(-1)
        if p.shape != (cb.PROPRIO_DIM,):
            raise RequestError("proprio", "bad_shape", f"expected {cb.PROPRIO_DIM} floats or None, found {p.size}")
        state = torch.from_numpy(p[None, :self.state_dim].copy()) if self.state_dim else None
        return Observation(torch.from_numpy(np.stack(views)[None]), [lang], state)

    def _infer(self, msg: dict) -> dict:
        obs = self._observation(msg)
        steps = int(self.wam.cfg.num_steps)
        noise = torch.randn(1, self.wam.noise_dim(), generator=torch.Generator().manual_seed(self.seed))
        with torch.no_grad():
            prior = self.wam.predict(obs, steps=steps, latent_step=steps, noise=noise)
        chunk = np.zeros((CHUNK, ACTION_DIM), np.float32)
        if prior.trajectory is not None and self.stats is not None:
            traj = prior.trajectory[0].float().cpu().numpy()[:CHUNK]  # (Tw, Aw) raw
            aw = traj.shape[1]
            norm = ActionStats(self.stats.low[:aw], self.stats.high[:aw]).to_normalized(traj)
            chunk[:len(norm), :aw] = norm
            chunk[len(norm):, :aw] = norm[-1]
        empty = np.zeros((1,), np.uint8)
        return {"status": "ok", "type": "inference_result",
                "data": {"action_chunk": chunk,
                         "future_image_latents": cb.release_from_tokens(prior.latent[0].float().cpu().numpy()),
                         "future_primary": empty, "future_wrist": empty, "value": 0.0}}
