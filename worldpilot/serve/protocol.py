"""The serving protocol: what a request may hold, how it is checked, and the error reply (docs/serve.md).

A request is one msgpack map: a (H, W, 3) uint8 image under each camera name the server announced, a (S,)
float state under "state", the instruction under "instruction" (or openpi's "prompt"), and optionally
`reset: true`, `noise` ((K, A) float32, the flow's starting noise) or `seed` (int; the server draws that noise
as `np.random.default_rng(seed).standard_normal((K, A), dtype=np.float32)`). Anything else is refused.

Every check names the field it failed on, so a client sees `{"error": {"field": "wrist", "code": "bad_shape",
"message": "..."}}` rather than a traceback, and can fix the request and go on on the same connection (or, in
the server's openpi error mode, the same words as a text frame, which openpi's client raises as an exception).

A server may also take other clients' key names (`request_keys`, `serve --request-keys`): "openpi-libero" is
what openpi's LIBERO example client sends (`observation/image`, `observation/wrist_image`, `observation/state`,
`prompt`), mapped onto the policy's first and second camera and its state; `KEY=FIELD,...` names a map of one's
own. Imports only numpy (the light client uses `ServerError`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worldpilot.errors import UserError
from worldpilot.msgpack_numpy import InvalidArray

PROTOCOL_VERSION = 1
OPTIONAL_KEYS = ("reset", "noise", "seed")
METADATA_KEYS = ("action_horizon", "action_dim", "camera_names", "image_size", "state_dim")


class RequestError(Exception):
    """A request the server will not run; becomes the error reply. `field` is "message" for a whole-message error."""

    def __init__(self, field: str, code: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.code, self.message = field, code, message

    def reply(self) -> dict:
        return {"error": {"field": self.field, "code": self.code, "message": self.message}}


class ServerError(RuntimeError):
    """Raised by the client when the server answered with an error reply."""

    def __init__(self, error: dict):
        self.field, self.code, self.message = error.get("field"), error.get("code"), error.get("message", "")
        where = f" (field {self.field!r})" if self.field else ""
        super().__init__(f"policy server refused the request{where}: [{self.code}] {self.message}")


# openpi's LIBERO example client (examples/libero/main.py): its two images and its 8-D state (end-effector
# position, axis-angle, the two gripper joints); the prompt is a key of ours already
OPENPI_LIBERO_KEYS = ("observation/image", "observation/wrist_image", "observation/state")
REQUEST_KEY_PRESETS = ("openpi-libero",)


class KeyMapError(UserError, ValueError):
    """A --request-keys the server cannot use."""


def request_key_map(text: str | None, camera_names: tuple[str, ...]) -> dict[str, str]:
    """--request-keys as {client key: our field}: "openpi-libero", or "KEY=FIELD,..." with FIELD one of the
    policy's cameras, "state" or "instruction"; "" or None: no renaming."""
    if not text:
        return {}
    fields = (*camera_names, "state", "instruction")
    if text == "openpi-libero":
        if not camera_names:
            raise KeyMapError("--request-keys openpi-libero: the policy has no camera to map observation/image to")
        out = {OPENPI_LIBERO_KEYS[0]: camera_names[0], OPENPI_LIBERO_KEYS[2]: "state"}
        if len(camera_names) > 1:
            out[OPENPI_LIBERO_KEYS[1]] = camera_names[1]
        return out
    out = {}
    for part in (x.strip() for x in text.split(",") if x.strip()):
        key, eq, field = part.partition("=")
        if not eq or not key or not field:
            raise KeyMapError(f"--request-keys: expected {REQUEST_KEY_PRESETS[0]!r} or KEY=FIELD,..., found {part!r}")
        if field not in fields:
            raise KeyMapError(f"--request-keys {part}: FIELD must be one of {list(fields)}, found {field!r}")
        if key in out:
            raise KeyMapError(f"--request-keys: key {key!r} given twice")
        out[key] = field
    if len(set(out.values())) != len(out):
        raise KeyMapError(f"--request-keys: two keys map to one field in {text!r}")
    return out


@dataclass(frozen=True)
class ObsSpec:
    """The shapes a request must have, taken from the policy's metadata."""

    camera_names: tuple[str, ...]
    image_hw: tuple[int, int]
    state_dim: int
    action_horizon: int
    action_dim: int
    request_keys: tuple[tuple[str, str], ...] = ()  # (client key, our field): see request_key_map

    @staticmethod
    def from_metadata(meta: dict) -> ObsSpec:
        missing = [k for k in METADATA_KEYS if k not in meta]
        if missing:
            raise ValueError(f"policy metadata: missing {missing} (has {sorted(meta)})")
        size = meta["image_size"]
        hw = (int(size), int(size)) if np.isscalar(size) else tuple(int(n) for n in size)
        if len(hw) != 2:
            raise ValueError(f"policy metadata: image_size must be an int or (H, W), found {size!r}")
        cams = tuple(str(c) for c in meta["camera_names"])
        clash = set(cams) & {"state", "instruction", "prompt", *OPTIONAL_KEYS}
        if clash:
            raise ValueError(f"policy metadata: camera names {sorted(clash)} clash with request keys")
        return ObsSpec(cams, hw, int(meta["state_dim"]), int(meta["action_horizon"]), int(meta["action_dim"]))


@dataclass
class Request:
    """A checked request: `obs` is what `Policy.infer` takes (images and state copied, writable)."""

    obs: dict
    noise: np.ndarray | None = None  # (K, A) float32
    reset: bool = False


def _array(msg: dict, field: str) -> np.ndarray:
    x = msg[field]
    if isinstance(x, InvalidArray):
        raise RequestError(field, "bad_array", f"could not decode the array: {x.reason}")
    if not isinstance(x, np.ndarray):
        raise RequestError(field, "bad_type", f"expected a msgpack_numpy ndarray, found {type(x).__name__}")
    return x


def _float_array(msg: dict, field: str, shape: tuple[int, ...], what: str) -> np.ndarray:
    x = _array(msg, field)
    if x.dtype not in (np.float32, np.float64):
        raise RequestError(field, "bad_dtype", f"expected float32 {what}, found dtype {x.dtype}")
    if x.shape != shape:
        raise RequestError(field, "bad_shape", f"expected shape {shape} ({what}), found {x.shape}")
    if not np.isfinite(x).all():
        raise RequestError(field, "not_finite", f"contains NaN or Inf at flat index {int(np.flatnonzero(~np.isfinite(x))[0])}")
    return x.astype(np.float32)  # a writable copy


def parse_request(msg, spec: ObsSpec) -> Request:
    """Check one decoded message against `spec`; raise RequestError naming the first bad field (as the client
    named it, when the server renames keys)."""
    try:
        return _parse(msg, spec)
    except RequestError as err:
        theirs = {ours: key for key, ours in spec.request_keys}
        if err.field in theirs:
            raise RequestError(theirs[err.field], err.code, f"{err.message} (sent as {theirs[err.field]!r})") from None
        raise


def _parse(msg, spec: ObsSpec) -> Request:
    if not isinstance(msg, dict):
        raise RequestError("message", "bad_message", f"expected a msgpack map (the observation), found {type(msg).__name__}")
    msg = {(k.decode() if isinstance(k, bytes) else k): v for k, v in msg.items()}
    if spec.request_keys:  # another client's names for our fields (errors name the key the client sent)
        renamed, keys = {}, dict(spec.request_keys)
        for key, v in msg.items():
            ours = keys.get(key, key)
            if ours in renamed:
                raise RequestError(key, "conflict", f"{key!r} and another key both give {ours!r}; send one")
            renamed[ours] = v
        msg = renamed
    allowed = {*spec.camera_names, "state", "instruction", "prompt", *OPTIONAL_KEYS}
    for key in msg:
        if key not in allowed:
            if isinstance(msg[key], np.ndarray) and msg[key].ndim == 3:
                raise RequestError(str(key), "unknown_camera",
                                   f"unknown camera {key!r}; this policy's cameras are {list(spec.camera_names)}")
            extra = f" (or, renamed, {sorted(k for k, _ in spec.request_keys)})" if spec.request_keys else ""
            raise RequestError(str(key), "unknown_key", f"unknown key {key!r}; expected {sorted(allowed)}{extra}")
    obs = {}
    h, w = spec.image_hw
    for cam in spec.camera_names:
        if cam not in msg:
            raise RequestError(cam, "missing", f"missing camera image {cam!r} ((H, W, 3) = ({h}, {w}, 3) uint8)")
        img = _array(msg, cam)
        if img.dtype != np.uint8:
            raise RequestError(cam, "bad_dtype", f"expected uint8 image, found dtype {img.dtype}")
        if img.shape != (h, w, 3):
            raise RequestError(cam, "bad_shape", f"expected shape ({h}, {w}, 3), found {img.shape}")
        obs[cam] = img.copy()
    if spec.state_dim > 0 or "state" in msg:
        if "state" not in msg:
            raise RequestError("state", "missing", f"missing state ((S,) = ({spec.state_dim},) float32)")
        obs["state"] = _float_array(msg, "state", (spec.state_dim,), "(S,) state")
    obs["instruction"] = _instruction(msg)
    noise = None
    if "noise" in msg and "seed" in msg:
        raise RequestError("seed", "conflict", "give either noise or seed, not both")
    if "noise" in msg:
        noise = _float_array(msg, "noise", (spec.action_horizon, spec.action_dim), "(K, A) noise")
    elif "seed" in msg:
        seed = msg["seed"]
        if isinstance(seed, np.integer):
            seed = int(seed)
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise RequestError("seed", "bad_type", f"expected a non-negative int, found {seed!r:.40}")
        noise = seed_noise(seed, spec.action_horizon, spec.action_dim)
    reset = msg.get("reset", False)
    if not isinstance(reset, (bool, np.bool_)):
        raise RequestError("reset", "bad_type", f"expected true or false, found {reset!r:.40}")
    return Request(obs, noise, bool(reset))


def _instruction(msg: dict) -> str:
    given = [k for k in ("instruction", "prompt") if k in msg]
    if not given:
        raise RequestError("instruction", "missing", "missing instruction (a string under 'instruction' or 'prompt')")
    for k in given:
        if not isinstance(msg[k], str):
            raise RequestError(k, "bad_type", f"expected a string, found {type(msg[k]).__name__}")
    if len(given) == 2 and msg["instruction"] != msg["prompt"]:
        raise RequestError("prompt", "conflict", "'instruction' and 'prompt' differ; send one")
    return msg[given[0]]


def seed_noise(seed: int, horizon: int, width: int) -> np.ndarray:
    """The (K, A) starting noise a request's `seed` stands for (clients can reproduce it locally)."""
    return np.random.default_rng(seed).standard_normal((horizon, width), dtype=np.float32)
