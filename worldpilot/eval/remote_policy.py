"""`eval --server ws://HOST:PORT`: the rollout's env slots asked by a policy server instead of a local checkpoint.

    worldpilot eval --server ws://127.0.0.1:8000 --suite libero-plus --libero-plus-root CLONE --out EVAL
    worldpilot eval --server ws://127.0.0.1:9883 --server-format worldpilot-release \
        --server-run RUN/checkpoints/steps_50000_pytorch_model.pt --suite libero-plus ... --out EVAL

Two wire formats (`--server-format`), both websocket + msgpack with openpi's numpy encoding:

- `worldpilot` (default): `worldpilot serve` (docs/serve.md). The request is the env's observation with the
  episode's flow noise, so an evaluation through the server gives the in-process one's episodes.
- `worldpilot-release`: the release's `deployment/model_server/server_policy.py` (ZefuLin/WorldPilot a30e1fb), as its
  LIBERO-Plus client (`examples/LIBERO-plus/eval_files/model2libero_interface.py`) talks to it. Its first message is
  `{"env": "simpler_env"}`; a request is `{"examples": [{"image": [primary, wrist], "cosmos_image": [primary,
  wrist], "lang": str, "proprio": None}], "do_sample": False, "use_ddim": True, "num_ddim_steps": 10}`, the
  images uint8 224 x 224 from 256 px renders (`image`: turned 180 degrees, as the env's frames already are, area
  resized; `cosmos_image`: upright, bilinear); the reply is `{"status": "ok", "data": {"normalized_actions":
  (1, T, D)}}`, or `{"status": "error", "error": {"message"}}`, or a text frame with the traceback (the server then
  closes the connection). The client keeps the last 7 of D, clips to [-1, 1], snaps the gripper to 0 / 1 and maps
  the masked dimensions from [-1, 1] onto the min / max of the run's `dataset_statistics.json` (`--server-run`,
  `--server-unnorm-key`); the gripper becomes LIBERO's -1 (open) / +1 (close). T is the run's `config.yaml`
  `framework.action_model.future_action_window_size + 1`, executed whole unless `--replan-every` says otherwise.
  The server draws its own noise and keeps no episode state: its episodes do not repeat exactly.

A server that cannot be reached, does not answer within `--server-timeout` seconds, closes the connection or refuses
a request raises `PolicyServerError`, one line naming the server: the evaluation stops there with its finished
episodes kept, and the same command resumes it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from worldpilot.errors import UserError
from worldpilot.eval.rollout import PolicySource
from worldpilot.serve.client import ServerError, WebsocketClientPolicy
from worldpilot.settings import setting

FORMATS = ("worldpilot", "worldpilot-release")
RELEASE_RENDER = 256  # the release's LIBERO evaluation renders at 256 px (LIBERO_ENV_RESOLUTION) ...
RELEASE_INPUT = 224  # ... and resizes to 224 for the policy and for Cosmos
RELEASE_ACTION_DIM = 7  # LIBERO's OSC delta (6) and gripper; the release's model may emit more, the last 7 are read
RELEASE_REQUEST = {"do_sample": False, "use_ddim": True, "num_ddim_steps": 10}  # what the release's client sends


class PolicyServerError(UserError, RuntimeError):
    """The policy server could not be reached, stalled, closed the connection or refused a request."""


@dataclass(frozen=True)
class ServerOptions:
    """How `eval --server` talks to its policy server (flags of a group of their own, worldpilot/settings.py)."""

    server_format: str = setting("worldpilot", "the server's wire format: worldpilot (`worldpilot serve`) or "
                                               "worldpilot-release (the release's deployment/model_server; needs "
                                               "--server-run)", choices=FORMATS)
    server_timeout: float = setting(120.0, "seconds to wait for the policy server, to connect and for each reply; "
                                           "past them the run stops naming the server, its finished episodes kept "
                                           "(the same command resumes)", kind=float)
    server_run: str | None = setting(None, "--server-format worldpilot-release: the release's checkpoint "
                                           "(RUN/checkpoints/steps_N_pytorch_model.pt) or its RUN directory; its "
                                           "dataset_statistics.json unnormalizes the actions and its config.yaml "
                                           "gives the chunk, as the release's eval client reads them", kind=str,
                                     metavar="PATH")
    server_unnorm_key: str | None = setting(None, "--server-format worldpilot-release: the dataset in "
                                                  "dataset_statistics.json whose action statistics apply (the "
                                                  "release's scripts pass franka; default: the only one)", kind=str,
                                            metavar="KEY")

    def source(self, server: str) -> RemoteSource:
        """The rollout's policy source for `server`, the options checked."""
        if self.server_timeout <= 0:
            raise PolicyServerError(f"--server-timeout: expected seconds > 0, found {self.server_timeout:g}")
        release = self.server_format == "worldpilot-release"
        if release and not self.server_run:
            raise PolicyServerError("--server-format worldpilot-release: expected --server-run PATH (the release's "
                                    "checkpoint .pt or its run directory: the client unnormalizes the server's actions "
                                    "with its dataset_statistics.json, as the release's eval client does), found none")
        if not release and (self.server_run or self.server_unnorm_key):
            raise PolicyServerError("--server-run / --server-unnorm-key: only with --server-format worldpilot-release "
                                    "(a `worldpilot serve` server unnormalizes its own actions)")
        run = str(Path(self.server_run).resolve()) if release else None
        if release:
            read_release_run(run, self.server_unnorm_key)  # a bad path or statistics fail here, before any env
        return RemoteSource(server=server, server_format=self.server_format, timeout_s=float(self.server_timeout),
                            release_run=run, unnorm_key=self.server_unnorm_key)


SERVER_GROUP = (ServerOptions, "a policy server instead of a checkpoint (--server; docs/serve.md, docs/libero.md)")


@dataclass(frozen=True)
class RemoteSource(PolicySource):
    """`PolicySource(server=...)` with its wire format and timeout: each env slot gets a client of its own
    (`open()` returns the function that makes one), in this process or in each spawned worker."""

    server_format: str = "worldpilot"
    timeout_s: float = 120.0
    release_run: str | None = None
    unnorm_key: str | None = None

    def open(self):
        return self.connect

    def connect(self):
        if self.server_format == "worldpilot-release":
            return ReleaseClient(self.server, self.release_run, self.unnorm_key, self.timeout_s)
        return ServerClient(self.server, self.timeout_s)

    @property
    def record(self) -> dict | None:
        """What eval_config.json records of the format (an episode's outcome depends on it); None for ours."""
        if self.server_format == "worldpilot":
            return None
        return {"format": self.server_format, "run": self.release_run, "unnorm_key": self.unnorm_key}

    def run_with(self) -> dict:
        """How the server's policy is meant to run, from its metadata: {"replan_every": n} when it says."""
        client = self.connect()
        try:
            n = client.metadata.get("replan_every")
        finally:
            client.close()
        return {"replan_every": int(n)} if isinstance(n, int) and n >= 1 else {}


def format_record(source: PolicySource) -> dict | None:
    """What eval_config.json records of a source's wire format (`RemoteSource.record`); None for any other source."""
    return source.record if isinstance(source, RemoteSource) else None


class ServerClient:
    """A `worldpilot serve` server as the rollout's per-slot client (`metadata`, `infer`, `reset`, `close`), its
    failures raised as `PolicyServerError`. The API key, if the server wants one, comes from $WORLDPILOT_API_KEY."""

    def __init__(self, uri: str, timeout_s: float = 120.0):
        self.uri = uri
        try:
            self._client = WebsocketClientPolicy(uri, api_key=os.environ.get("WORLDPILOT_API_KEY") or None,
                                                 connect_timeout_s=timeout_s, request_timeout_s=timeout_s)
        except Exception as err:  # noqa: BLE001 - refused, unreachable, a bad address, a wrong API key
            raise PolicyServerError(f"--server {uri}: cannot reach the policy server ({err}); start it (`worldpilot "
                                    "serve --checkpoint RUN --port PORT`, or the release's deployment/model_server "
                                    "with --server-format worldpilot-release), then run the same command") from None
        self.metadata = self._checked(dict(self._client.metadata))

    def _checked(self, meta: dict) -> dict:
        missing = [k for k in ("action_horizon", "action_dim") if k not in meta]
        if missing:
            hint = ("; it looks like the release's deployment/model_server: add --server-format worldpilot-release "
                    "--server-run RUN" if meta.get("env") == "simpler_env" else "")
            raise PolicyServerError(f"--server {self.uri}: its metadata lacks {missing}: not a `worldpilot serve` "
                                    f"server (found keys {sorted(meta)}){hint}")
        return meta

    def infer(self, obs: dict) -> dict:
        return self._call(obs)

    def _call(self, request: dict) -> dict:
        try:
            return self._client.infer(request)
        except TimeoutError as err:
            raise PolicyServerError(f"--server {self.uri}: {err} (the policy server stalled; --server-timeout S for "
                                    "a slower one)") from None
        except ServerError as err:
            raise self._refused(err) from None
        except (ConnectionError, OSError) as err:
            raise PolicyServerError(f"--server {self.uri}: the policy server went away ({err}); restart it") from None

    def _refused(self, err: ServerError) -> PolicyServerError:
        return PolicyServerError(f"--server {self.uri}: {err}")

    def reset(self) -> None:
        self._client.reset()

    def close(self) -> None:
        self._client.close()


class ReleaseClient(ServerClient):
    """The release's model server (module docstring) behind the same per-slot interface: the env's frames become its
    `examples` request, its `normalized_actions` the chunk in LIBERO's units."""

    def __init__(self, uri: str, run: str, unnorm_key: str | None = None, timeout_s: float = 120.0):
        self.stats, self.chunk = read_release_run(run, unnorm_key)
        super().__init__(uri, timeout_s)

    def _checked(self, meta: dict) -> dict:
        if meta.get("server") == "worldpilot":
            raise PolicyServerError(f"--server {self.uri} is a `worldpilot serve` server: drop --server-format "
                                    "worldpilot-release and --server-run")
        return {"action_horizon": self.chunk, "action_dim": RELEASE_ACTION_DIM, "replan_every": self.chunk,
                "image_size": [RELEASE_RENDER, RELEASE_RENDER], "camera_names": ["agentview", "wrist"],
                "preset": "worldpilot-release", "server_metadata": meta}

    def infer(self, obs: dict) -> dict:
        reply = self._call(release_request(obs))
        return {"actions": release_actions(reply, self.stats, self.chunk, self.uri), "server_timing": {}}

    def _refused(self, err: ServerError) -> PolicyServerError:
        """An error reply (`{"status": "error", "error": {"message"}}`) or the traceback as a text frame: its
        last line."""
        last = (err.message or "").strip().splitlines()[-1:] or ["(no message)"]
        return PolicyServerError(f"--server {self.uri}: the release's model server failed: {last[0]}")

    def reset(self) -> None:
        """The release's server keeps no episode state (its client resets only its own history)."""


# ---- the release's formats ----------------------------------------------------------------------------------------


def _resize(img: np.ndarray, size: int, resample) -> np.ndarray:
    from PIL import Image

    if img.shape[:2] == (size, size):
        return np.ascontiguousarray(img)
    return np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize((size, size), resample))


def release_request(obs: dict) -> dict:
    """The release's request for one observation of a LIBERO env of ours (agentview and wrist turned 180 degrees,
    as the release's `image`; robosuite's raw frame flipped upside down, its `cosmos_image`, is ours mirrored)."""
    from PIL import Image

    views = [np.asarray(obs[k]) for k in ("agentview", "wrist")]
    image = [_resize(v, RELEASE_INPUT, Image.Resampling.BOX) for v in views]  # cv2's INTER_AREA, in PIL
    cosmos = [_resize(v[:, ::-1], RELEASE_INPUT, Image.Resampling.BILINEAR) for v in views]
    example = {"image": image, "cosmos_image": cosmos, "lang": str(obs["instruction"]), "proprio": None}
    return {"examples": [example], **RELEASE_REQUEST}


def release_actions(reply: dict, stats: dict, chunk: int, uri: str = "the server") -> np.ndarray:
    """(chunk, 7) float32 LIBERO actions from the release server's reply, unnormalized as its eval client does."""
    if reply.get("status") != "ok" or not isinstance(reply.get("data"), dict):
        err = reply.get("error") if isinstance(reply.get("error"), dict) else {}
        raise PolicyServerError(f"--server {uri}: the release's model server answered status "
                                f"{reply.get('status')!r}: {err.get('message', 'no data')}")
    raw = reply["data"].get("normalized_actions")
    a = np.asarray(raw, dtype=np.float64) if isinstance(raw, np.ndarray) else None
    if a is None or a.ndim != 3 or a.shape[0] != 1 or a.shape[1] != chunk or a.shape[2] < RELEASE_ACTION_DIM:
        raise PolicyServerError(f"--server {uri}: data.normalized_actions: expected an array of shape (1, {chunk}, "
                                f">= {RELEASE_ACTION_DIM}) (the chunk from the run's config.yaml), found "
                                f"{getattr(raw, 'shape', type(raw).__name__)}")
    a = np.clip(a[0, :, -RELEASE_ACTION_DIM:], -1.0, 1.0)  # (T, 7)
    a[:, 6] = np.where(a[:, 6] < 0.5, 0.0, 1.0)  # the gripper snapped to 0 (close) / 1 (open)
    lo, hi, mask = stats["min"], stats["max"], stats["mask"]
    a = np.where(mask, 0.5 * (a + 1.0) * (hi - lo) + lo, a)
    a[:, 6] = 1.0 - 2.0 * (a[:, 6] > 0.5)  # LIBERO's gripper: -1 open, +1 close
    return a.astype(np.float32)


def _release_files(run: str | Path) -> Path:
    """The release's run directory from its checkpoint (RUN/checkpoints/*.pt) or the directory itself."""
    path = Path(run)
    if path.is_file() and path.suffix == ".pt":
        return path.parents[1]
    if path.is_dir():
        return path
    raise PolicyServerError(f"--server-run: expected the release's checkpoint (RUN/checkpoints/steps_N_pytorch_model"
                            f".pt) or its run directory, found {'no file' if not path.exists() else 'a file'} {path}")


def read_release_run(run: str | Path, unnorm_key: str | None = None) -> tuple[dict, int]:
    """({"min", "max", "mask"} of the action statistics, the chunk length) from the release's run directory."""
    root = _release_files(run)
    stats_path, cfg_path = root / "dataset_statistics.json", root / "config.yaml"
    for p in (stats_path, cfg_path):
        if not p.is_file():
            raise PolicyServerError(f"--server-run {run}: expected {p.name} in {root} (the release's run directory "
                                    "holds it beside checkpoints/), found none")
    try:
        data = json.loads(stats_path.read_text())
    except ValueError as err:
        raise PolicyServerError(f"{stats_path}: not JSON ({err})") from None
    if not isinstance(data, dict) or not data:
        raise PolicyServerError(f"{stats_path}: expected a map of dataset names to statistics, found {data!r:.80}")
    if unnorm_key is None and len(data) != 1:
        raise PolicyServerError(f"{stats_path}: holds {sorted(data)}; expected --server-unnorm-key naming one")
    key = unnorm_key if unnorm_key is not None else next(iter(data))
    if key not in data:
        raise PolicyServerError(f"--server-unnorm-key: expected one of {sorted(data)} ({stats_path}), found {key!r}")
    return _action_stats(stats_path, key, data[key]), _chunk(cfg_path)


def _action_stats(path: Path, key: str, entry) -> dict:
    action = entry.get("action") if isinstance(entry, dict) else None
    out = {}
    for name in ("min", "max", "mask"):
        v = (action or {}).get(name, [True] * RELEASE_ACTION_DIM if name == "mask" else None)
        arr = np.asarray(v, dtype=bool if name == "mask" else np.float64) if isinstance(v, list) else None
        if arr is None or arr.shape[-1:] != (RELEASE_ACTION_DIM,) or arr.ndim != 1:
            raise PolicyServerError(f"{path}: field {key}.action.{name}: expected a list of {RELEASE_ACTION_DIM} "
                                    f"{'booleans' if name == 'mask' else 'numbers'}, found {v!r:.80}")
        out[name] = arr
    return out


def _chunk(path: Path) -> int:
    import yaml

    try:
        cfg = yaml.safe_load(path.read_text())
        n = cfg["framework"]["action_model"]["future_action_window_size"]
    except (yaml.YAMLError, KeyError, TypeError) as err:
        raise PolicyServerError(f"{path}: field framework.action_model.future_action_window_size: expected an "
                                f"integer >= 0, found none ({type(err).__name__})") from None
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise PolicyServerError(f"{path}: field framework.action_model.future_action_window_size: expected an "
                                f"integer >= 0, found {n!r}")
    return n + 1
