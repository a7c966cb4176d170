"""The release's Cosmos world-model server as a WAM: `--wam cosmos-bridge://HOST:PORT[?options]`.

The paper's authors serve Cosmos Policy behind their `cosmos_bridge` protocol (docs/wam.md, "The release's Cosmos
server: cosmos-bridge://"): websocket + msgpack with openpi's numpy encoding (worldpilot/msgpack_numpy.py). On
connect the server sends its metadata `{"env": "cosmos_advisor", "chunk_size": 16, "action_dim": 7}`; then each
request, one observation,

    {"type": "infer", "primary": (224, 224, 3) uint8, "wrist": (224, 224, 3) uint8, "lang": str,
     "proprio": 9 floats | None (the server uses zeros), "flip_images": bool}

gets `{"status": "ok", "type": "inference_result", "data": {"action_chunk": (16, 7) float in Cosmos's normalized
[-1, 1] units, "future_image_latents": (2, 16, 28, 28) float ordered [wrist, primary], "future_primary",
"future_wrist" (decoded images), "value": float}}`. An error is (our reading) a map whose "status" is not "ok" or
whose "type" is "error", its message under "error" (a map with "message", or a string) or "message"; or a text
frame (the server's handler raised: its traceback).

`CosmosBridgeWam` presents that server as the WAM the rest of World Pilot uses (RemoteWam's interface: `cfg`,
`hash`, `kind`, `predict` -> WamPrior, `noise_dim`, `indexed_noise`), one infer request per observation:

- images: the policy's views `views` = (primary, wrist) (default 0, 1: agentview, wrist), resized to 224 x 224
  (bilinear) unless already that size; `flip_images` from `?flip=1` (default 0: our frames are upright).
- proprio: `?proprio=none` (default: None, as the release's cache was made) or `pad` (the raw state, zero-padded
  to 9; for a state already in Cosmos's proprio order).
- latent: by default one token per camera, [wrist, primary] as the release orders them, each its 16 x 28 x 28
  latent flattened: Nz = 2, Cz = 12,544, the layout `import-priors --format worldpilot-release` gives the
  release's cache (and the release's own fusion reads), so a policy trained on that cache steers online by the
  same tokens. `?pool=P` (P dividing 28) instead: tokens [primary cells, wrist cells], each camera's 28 x 28 grid
  average-pooled over P x P cells, a cell's 16 channels its token: Nz = 2 (28/P)^2, Cz = 16 (`tokens_from_release`).
- trajectory: `action_chunk` to raw robot units with the action statistics (`?stats=PATH` or
  $WORLDPILOT_COSMOS_STATS): raw = (x + 1) / 2 (max - min) + min, per dimension (`ActionStats`). `?trajectory=0`
  drops it (an action-free WAM; then no statistics are needed).
- noise, steps and latent_step are ignored (the server samples on its own); `value` is not used.

A reply that does not come within the timeout (120 s; `?timeout=S` or $WORLDPILOT_WAM_TIMEOUT_S) raises; a dropped
connection is reopened once and the request sent again, then raises. Every error is a `CosmosBridgeError` (a
`WamServerError`, so an evaluation stops on it keeping its finished episodes) naming the server and the field.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace
from urllib.parse import parse_qs, urlsplit

import numpy as np
import torch

from worldpilot import msgpack_numpy
from worldpilot.types import Observation, WamPrior
from worldpilot.wam.remote import DEFAULT_TIMEOUT_S, RemoteWam, WamServerError

log = logging.getLogger("worldpilot.cosmos_bridge")

SCHEME = "cosmos-bridge"
ENV = "cosmos_advisor"
SIDE = 224  # the release's image size
CAMERAS = ("primary", "wrist")  # our token order; the release's latents come as [wrist, primary]
LATENT_CHANNELS, LATENT_GRID = 16, 28
PROPRIO_DIM = 9
STATS_ENV = "WORLDPILOT_COSMOS_STATS"
OPTIONS = ("timeout", "stats", "pool", "flip", "proprio", "views", "chunk_size", "action_dim", "trajectory")


class CosmosBridgeError(WamServerError):
    """The release's Cosmos server could not be reached, stalled, refused a request or answered malformed."""


def is_cosmos_bridge(location) -> bool:
    return isinstance(location, str) and location.startswith(SCHEME + "://")


# ---- the address -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BridgeOptions:
    """What a `cosmos-bridge://HOST:PORT?...` address says (module docstring)."""

    url: str  # ws://HOST:PORT
    timeout_s: float = DEFAULT_TIMEOUT_S
    stats: str | None = None
    pool: int = 0  # 0: one token per camera (the release cache's layout); P > 0: the grid pooled over P x P cells
    flip: bool = False
    proprio: str = "none"
    views: tuple[int, int] = (0, 1)
    chunk_size: int = 16
    action_dim: int = 7
    trajectory: bool = True


def _flag(uri: str, name: str, text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise CosmosBridgeError(f"--wam {uri}: ?{name}= expects 0 or 1, found {text!r}")


def _number(uri: str, name: str, text: str, kind=int):
    try:
        v = kind(text)
    except ValueError:
        raise CosmosBridgeError(f"--wam {uri}: ?{name}= expects a {kind.__name__}, found {text!r}") from None
    if v <= 0:
        raise CosmosBridgeError(f"--wam {uri}: ?{name}= must be > 0, found {text!r}")
    return v


def parse_address(uri: str) -> BridgeOptions:
    """`cosmos-bridge://HOST:PORT?opt=value&...` -> BridgeOptions; an unknown or bad option is named."""
    parts = urlsplit(uri)
    if parts.scheme != SCHEME or not parts.netloc:
        raise CosmosBridgeError(f"--wam {uri}: expected cosmos-bridge://HOST:PORT[?options]")
    q = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    unknown = sorted(set(q) - set(OPTIONS))
    if unknown:
        raise CosmosBridgeError(f"--wam {uri}: unknown option(s) {unknown} (known: {list(OPTIONS)})")
    kw = {"url": f"ws://{parts.netloc}{parts.path}", "stats": q.get("stats") or os.environ.get(STATS_ENV) or None,
          "timeout_s": _number(uri, "timeout", q.get("timeout", os.environ.get("WORLDPILOT_WAM_TIMEOUT_S",
                                                                             str(DEFAULT_TIMEOUT_S))), float)}
    for name in ("chunk_size", "action_dim"):
        if name in q:
            kw[name] = _number(uri, name, q[name])
    if "pool" in q:
        kw["pool"] = 0 if q["pool"] == "0" else _number(uri, "pool", q["pool"])
    for name in ("flip", "trajectory"):
        if name in q:
            kw[name] = _flag(uri, name, q[name])
    if kw.get("pool") and LATENT_GRID % kw["pool"]:
        raise CosmosBridgeError(f"--wam {uri}: ?pool= must divide {LATENT_GRID} (1, 2, 4, 7, 14, 28), found {kw['pool']}")
    if q.get("proprio", "none") not in ("none", "pad"):
        raise CosmosBridgeError(f"--wam {uri}: ?proprio= expects 'none' or 'pad', found {q['proprio']!r}")
    kw["proprio"] = q.get("proprio", "none")
    if "views" in q:
        try:
            views = tuple(int(x) for x in q["views"].split(","))
        except ValueError:
            views = ()
        if len(views) != 2 or min(views) < 0:
            raise CosmosBridgeError(f"--wam {uri}: ?views= expects PRIMARY,WRIST view indices (e.g. 0,1), found "
                                    f"{q['views']!r}")
        kw["views"] = views
    return BridgeOptions(**kw)


# ---- units and layouts (shared with the stand-in server, serve/cosmos_bridge_server.py) -------------------------
@dataclass(frozen=True)
class ActionStats:
    """Per-dimension action bounds: Cosmos's normalized [-1, 1] <-> raw robot units."""

    low: np.ndarray
    high: np.ndarray
    source: str = ""

    def to_raw(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float64) + 1.0) / 2.0 * (self.high - self.low) + self.low).astype(np.float32)

    def to_normalized(self, x: np.ndarray) -> np.ndarray:
        span = self.high - self.low
        safe = np.where(span > 1e-8, span, 1.0)
        out = np.where(span > 1e-8, 2.0 * (np.asarray(x, np.float64) - self.low) / safe - 1.0, 0.0)
        return out.astype(np.float32)


_STATS_LAYOUTS = ((None, "actions_min", "actions_max"), ("action", "min", "max"), ("actions", "min", "max"),
                  ("action", "q01", "q99"), ("actions", "q01", "q99"))


def load_action_stats(path: str | Path, action_dim: int | None = None, where: str = "--wam") -> ActionStats:
    """The action bounds from a statistics JSON: Cosmos's `actions_min`/`actions_max` (its dataset_statistics
    file), else `action`/`actions` -> `min`/`max` (LeRobot's meta/stats.json), else -> `q01`/`q99` (openpi's
    norm_stats, also under a top-level `norm_stats`)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CosmosBridgeError(f"{where}: the action statistics {path}: cannot read ({type(err).__name__}: {err})"
                                ) from None
    d = d.get("norm_stats", d) if isinstance(d, dict) else d
    for group, lo, hi in _STATS_LAYOUTS:
        g = d if group is None else d.get(group) if isinstance(d, dict) else None
        if isinstance(g, dict) and lo in g and hi in g:
            low, high = (np.asarray(g[k], np.float64).reshape(-1) for k in (lo, hi))
            name = f"{group + '.' if group else ''}{lo}/{hi}"
            if low.shape != high.shape or (action_dim is not None and low.shape != (action_dim,)):
                raise CosmosBridgeError(f"{where}: the action statistics {path}: {name} expected {action_dim} "
                                        f"values each, found {low.size} and {high.size}")
            if not (np.isfinite(low).all() and np.isfinite(high).all()) or (high < low).any():
                raise CosmosBridgeError(f"{where}: the action statistics {path}: {name} must be finite with "
                                        "min <= max per dimension")
            return ActionStats(low, high, f"{path} ({name})")
    raise CosmosBridgeError(f"{where}: the action statistics {path}: expected actions_min/actions_max, or "
                            "action.min/max, or action.q01/q99; found none of them")


def release_image(img: np.ndarray) -> np.ndarray:
    """One (H, W, 3) uint8 view -> (224, 224, 3) uint8, bilinear (unchanged when already 224 x 224)."""
    return resize_image(img, SIDE)


def resize_image(img: np.ndarray, side: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (side, side, 3) uint8, bilinear with antialiasing when shrinking; a no-op at that size."""
    img = np.asarray(img)
    if img.shape[:2] == (side, side):
        return np.ascontiguousarray(img)
    x = torch.from_numpy(np.array(img)).permute(2, 0, 1)[None].float()
    y = torch.nn.functional.interpolate(x, size=(side, side), mode="bilinear", align_corners=False,
                                        antialias=side < max(img.shape[:2]))
    return y[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def latent_shape(pool: int) -> tuple[int, int]:
    """(tokens, width) of the latent a `?pool=` gives (module docstring)."""
    if not pool:
        return 2, LATENT_CHANNELS * LATENT_GRID * LATENT_GRID
    g = LATENT_GRID // pool
    return 2 * g * g, LATENT_CHANNELS


def tokens_from_release(latents: np.ndarray, pool: int) -> np.ndarray:
    """(2, 16, 28, 28) [wrist, primary] -> with pool 0, (2, 12544): one token per camera in the release's order, its
    latent flattened (import-priors --format worldpilot-release's layout); with pool P > 0, (2 (28/P)^2, 16) tokens:
    primary's cells then wrist's, row-major, each cell the mean over P x P grid cells, its 16 channels the token."""
    if not pool:
        return np.ascontiguousarray(np.asarray(latents, np.float32).reshape(2, -1))
    x = np.asarray(latents, np.float64)[::-1]  # -> [primary, wrist]; float64: a constant cell pools to itself exactly
    g = LATENT_GRID // pool
    x = x.reshape(2, LATENT_CHANNELS, g, pool, g, pool).mean(axis=(3, 5))  # (2, 16, g, g)
    return np.ascontiguousarray(x.transpose(0, 2, 3, 1).reshape(2 * g * g, LATENT_CHANNELS), dtype=np.float32)


def release_from_tokens(tokens: np.ndarray) -> np.ndarray:
    """The inverse the stand-in server uses: (2 g^2, Cz <= 16) tokens [primary, wrist] -> (2, 16, 28, 28) [wrist,
    primary], each token's channels (zero-padded to 16) repeated over its 28/g x 28/g cells; g must divide 28."""
    n, c = tokens.shape
    g = int(round((n / 2) ** 0.5))
    if 2 * g * g != n or LATENT_GRID % g or c > LATENT_CHANNELS:
        raise ValueError(f"latent: a stand-in lays (2 g^2, <= {LATENT_CHANNELS}) tokens with g dividing "
                         f"{LATENT_GRID} on Cosmos's grid; found {tuple(tokens.shape)}")
    x = np.zeros((2, g, g, LATENT_CHANNELS), np.float32)
    x[..., :c] = np.asarray(tokens, np.float32).reshape(2, g, g, c)
    p = LATENT_GRID // g
    x = x.transpose(0, 3, 1, 2).repeat(p, axis=2).repeat(p, axis=3)  # (2, 16, 28, 28) [primary, wrist]
    return np.ascontiguousarray(x[::-1])


def proprio_for(state, mode: str):
    """One observation's raw state (S,) -> the request's `proprio`: None, or 9 floats (zero-padded)."""
    if mode == "none" or state is None:
        return None
    s = np.asarray(state, np.float32).reshape(-1)
    if s.size > PROPRIO_DIM:
        raise CosmosBridgeError(f"?proprio=pad: the state has {s.size} values; Cosmos's proprio has {PROPRIO_DIM}")
    return np.pad(s, (0, PROPRIO_DIM - s.size))


def _keys(d: dict) -> dict:
    return {(k.decode() if isinstance(k, bytes) else k): v for k, v in d.items()}


# ---- the client -------------------------------------------------------------------------------------------------
class CosmosBridgeWam(RemoteWam):
    """The release's Cosmos server as a WAM (module docstring). One connection, opened on construction and in each
    process that uses it (eval's workers each open their own); picklable."""

    kind = SCHEME

    def __init__(self, uri: str, timeout_s: float | None = None, connect_timeout_s: float = 30.0):
        self.address, self.opts = uri, parse_address(uri)
        self.uri = self.opts.url
        self.timeout_s = self.opts.timeout_s if timeout_s is None else float(timeout_s)
        self.connect_timeout_s = connect_timeout_s
        self.stats = None
        if self.opts.trajectory:
            if not self.opts.stats:
                raise CosmosBridgeError(f"--wam {uri}: the trajectory comes in Cosmos's normalized [-1, 1] units and "
                                        "needs the action statistics: add ?stats=PATH (the JSON the Cosmos server "
                                        f"was started with) or set ${STATS_ENV}; ?trajectory=0 drops the trajectory")
            self.stats = load_action_stats(self.opts.stats, self.opts.action_dim, f"--wam {uri}")
        self._ws, self._pid, self._lock = None, None, threading.Lock()
        self.metadata = self._connect()
        tokens, width = latent_shape(self.opts.pool)
        self.cfg = SimpleNamespace(num_views=2, image_size=SIDE, num_tokens=tokens, token_dim=width,
                                   traj_len=self.opts.chunk_size, action_dim=self.opts.action_dim,
                                   action_free=not self.opts.trajectory, num_steps=1)
        self.settings = {k: v for k, v in asdict(self.opts).items() if k not in ("url", "timeout_s")}
        self.handshake = {"server": SCHEME, "metadata": self.metadata, "noise_dim": {"actions": 1, "no_actions": 1}}
        self.hash = self._identity()

    def _identity(self) -> str:
        """What a cache records as this WAM: the server's metadata, the statistics' bytes and the options that shape
        a prior (not the address: the weights behind it are the server's)."""
        h = hashlib.sha256(json.dumps({"metadata": self.metadata, "settings": self.settings}, sort_keys=True,
                                      default=str).encode())
        if self.opts.stats and self.opts.trajectory:
            h.update(Path(self.opts.stats).read_bytes())
        return f"{SCHEME}:{h.hexdigest()}"

    # ---- transport ---------------------------------------------------------------------------------------------
    def _fail(self, what: str) -> CosmosBridgeError:
        return CosmosBridgeError(f"--wam {self.address}: {what}")

    def _connect(self) -> dict:
        from websockets.sync.client import connect

        try:
            self._ws = connect(self.uri, compression=None, max_size=None, open_timeout=self.connect_timeout_s,
                               legacy=True)
            meta = msgpack_numpy.unpackb(self._ws.recv(timeout=self.connect_timeout_s))
        except TimeoutError:
            self._drop()
            raise self._fail(f"no metadata from the Cosmos server within {self.connect_timeout_s:g} s") from None
        except Exception as err:  # noqa: BLE001 - refused, unreachable, closed during the handshake
            self._ws = None
            raise self._fail(f"cannot connect to the Cosmos server at {self.uri} ({type(err).__name__}: {err}); "
                             "start it (docs/wam.md, 'The release's Cosmos server') and run the same command "
                             "again (finished work is kept)") from None
        self._pid = os.getpid()
        self._check_metadata(meta)
        return meta

    def _check_metadata(self, meta) -> None:
        if not isinstance(meta, dict):
            self._drop()
            raise self._fail(f"metadata on connect: expected a map, found {type(meta).__name__}")
        meta = _keys(meta)
        if meta.get("server") == "worldpilot-wam":
            self._drop()
            raise self._fail("that is a `worldpilot serve-wam` server of protocol 1: use --wam ws://HOST:PORT")
        for name, expected in (("env", ENV), ("chunk_size", self.opts.chunk_size),
                               ("action_dim", self.opts.action_dim)):
            found = meta.get(name)
            if found != expected or type(found) is not type(expected):
                self._drop()
                hint = f" (set ?{name}={found} if that is meant)" if name != "env" and isinstance(found, int) else ""
                raise self._fail(f"metadata field {name!r} on connect: expected {expected!r}, found {found!r}{hint}")

    def _call(self, request: dict) -> dict:
        """Send one request, read its reply; a dropped connection is reopened once and the request sent again."""
        import websockets

        payload = msgpack_numpy.packb(request)
        with self._lock:
            for attempt in (1, 2):
                if self._ws is None or self._pid != os.getpid():  # a forked or spawned worker opens its own
                    self._connect()
                try:
                    self._ws.send(payload)
                    raw = self._ws.recv(timeout=self.timeout_s)
                    break
                except TimeoutError:
                    self._drop()
                    raise self._fail(f"no reply within {self.timeout_s:g} s (the Cosmos server stalled; it takes "
                                     "~1.4 s a chunk on a GPU; set ?timeout=S for a slower one)") from None
                except (websockets.ConnectionClosed, OSError) as err:
                    self._drop()
                    if attempt == 2:
                        raise self._fail(f"the Cosmos server closed the connection again after a reconnect ({err}); "
                                         "restart it and run the same command again (finished work is kept)"
                                         ) from None
                    log.warning("--wam %s: the connection dropped (%s); reconnecting once", self.address, err)
        return self._reply(raw)

    def _reply(self, raw) -> dict:
        """A reply frame -> its `data` map, or the error it carries, named."""
        if isinstance(raw, str):
            last = next((ln for ln in reversed(raw.strip().splitlines()) if ln.strip()), "")
            raise self._fail(f"the Cosmos server answered with a text frame, not a reply map (its handler raised?): "
                             f"{last[:300]}")
        try:
            reply = msgpack_numpy.unpackb(raw, strict=False)
        except Exception as err:  # noqa: BLE001
            raise self._fail(f"the reply is not msgpack ({type(err).__name__}: {err})") from None
        if not isinstance(reply, dict):
            raise self._fail(f"reply: expected a map, found {type(reply).__name__}")
        reply = _keys(reply)
        if reply.get("status", "ok") != "ok" or reply.get("type") == "error":
            e = reply.get("error")
            msg = _keys(e).get("message", e) if isinstance(e, dict) else e if e is not None else reply.get("message")
            raise self._fail(f"the Cosmos server refused the request (status {reply.get('status')!r}): {msg}")
        if reply.get("type") != "inference_result":
            raise self._fail(f"reply field 'type': expected 'inference_result', found {reply.get('type')!r}")
        if not isinstance(reply.get("data"), dict):
            found = "nothing" if "data" not in reply else type(reply["data"]).__name__
            raise self._fail(f"reply field 'data': expected a map, found {found}")
        return _keys(reply["data"])

    def _field(self, data: dict, name: str, shape: tuple, kind: str = "f") -> np.ndarray:
        """data[name] checked: an array of `shape`, float ('f') or uint8 ('u1'), finite."""
        want = "float" if kind == "f" else "uint8"
        x = data.get(name)
        if not isinstance(x, np.ndarray):
            found = "nothing" if name not in data else getattr(x, "reason", None) or type(x).__name__
            raise self._fail(f"reply field 'data.{name}': expected a {want} array of shape {shape}, found {found}")
        ok = x.dtype.kind == "f" if kind == "f" else x.dtype == np.uint8
        if not ok or x.shape != shape:
            raise self._fail(f"reply field 'data.{name}': expected a {want} array of shape {shape}, found {x.dtype} "
                             f"{tuple(x.shape)}")
        if kind == "f" and not np.isfinite(x).all():
            raise self._fail(f"reply field 'data.{name}': contains NaN or Inf")
        return x

    # ---- the WAM interface -------------------------------------------------------------------------------------
    def noise_dim(self, with_actions: bool | None = None) -> int:
        return 1  # the server samples on its own; the policy's draw is not sent

    def request(self, obs: Observation, i: int) -> dict:
        """Observation row i -> the release's infer request."""
        v = obs.images.shape[1]
        if max(self.opts.views) >= v:
            raise self._fail(f"?views={self.opts.views[0]},{self.opts.views[1]} names a view the policy does not "
                             f"have (it sends {v}: ?views=PRIMARY,WRIST picks them)")
        imgs = obs.images[i].cpu().numpy()
        state = None if obs.state is None else obs.state[i].float().cpu().numpy()
        return {"type": "infer", "primary": release_image(imgs[self.opts.views[0]]),
                "wrist": release_image(imgs[self.opts.views[1]]), "lang": str(obs.instruction[i]),
                "proprio": proprio_for(state, self.opts.proprio), "flip_images": bool(self.opts.flip)}

    @torch.no_grad()
    def predict(self, obs: Observation, steps: int = 5, latent_step: int = 5, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None, decode: bool = False, stop_step: int | None = None) -> WamPrior:
        latents, trajs, images = [], [], []
        chunk = (self.opts.chunk_size, self.opts.action_dim)
        for i in range(obs.batch_size):
            data = self._call(self.request(obs, i))
            z = self._field(data, "future_image_latents", (2, LATENT_CHANNELS, LATENT_GRID, LATENT_GRID))
            latents.append(tokens_from_release(z, self.opts.pool))
            if self.stats is not None:
                trajs.append(self.stats.to_raw(self._field(data, "action_chunk", chunk)))
            if decode:
                p = self._field(data, "future_primary", (SIDE, SIDE, 3), "u1")
                images.append(np.stack([p, self._field(data, "future_wrist", (SIDE, SIDE, 3), "u1")]))
        dev = obs.images.device
        out = {"latent": torch.from_numpy(np.stack(latents)).to(dev)}
        if trajs:
            out["trajectory"] = torch.from_numpy(np.stack(trajs)).to(dev)
        if images:
            out["image"] = torch.from_numpy(np.stack(images)).to(dev)
        return WamPrior(**out)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        raise self._fail("the Cosmos server decodes no latent it is sent (its decoded images come with predict's "
                         "reply: a decoded-image policy gets them there)")
