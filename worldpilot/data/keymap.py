"""Which features of a foreign LeRobot dataset are the policy's cameras, state and action: a key map, not code.

A key map is `KEY=ROLE` pairs, comma-separated, or a built-in name. KEY is a feature of the dataset's info.json:
the full name, or the name without LeRobot's `observation.images.` / `observation.` prefix. `a|b` tries a, then b,
so one map can fit several layouts of the same data. ROLE is `state`, `action`, or the name the policy gives that
camera (the name an env or a robot client sends the image under). Cameras keep the map's order.

    --key-map libero                                  # the LeRobot LIBERO datasets (v2.x and v3.0 layouts)
    --key-map image=agentview,wrist_image=wrist,state=state,actions=action

`libero` fits openpi's LIBERO dataset (features `image`, `wrist_image`, `state`, `actions`) and LeRobot's v3.0
conversion (`observation.images.image`, `observation.images.wrist_image`, `observation.state`, `action`); its
cameras become `agentview` and `wrist`, the names this project's envs use.
"""

from __future__ import annotations

from worldpilot.errors import UserError

KEY_MAPS = {
    "libero": {"image": "agentview", "wrist_image": "wrist", "state": "state", "actions|action": "action"},
}
PREFIXES = ("", "observation.images.", "observation.")
KEY_MAP_HELP = ("which features are the cameras (and their names), the state and the action: 'libero' (LeRobot's "
                "LIBERO datasets) or KEY=ROLE,... e.g. image=agentview,wrist_image=wrist,state=state,actions=action "
                "(docs/data.md); give train-wam, precompute and train the same map")


class KeyMapError(UserError, ValueError):
    """A key map names a feature the dataset does not have, or gives a feature a role it cannot play."""


def parse_key_map(text: str | dict | None) -> dict[str, str] | None:
    """'libero' or 'KEY=ROLE,...' (or an already parsed dict) -> {KEY: ROLE}; None stays None."""
    if text is None or isinstance(text, dict):
        return text
    if text in KEY_MAPS:
        return dict(KEY_MAPS[text])
    out: dict[str, str] = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        key, sep, role = part.partition("=")
        if not sep or not key.strip() or not role.strip():
            raise KeyMapError(f"--key-map: expected KEY=ROLE pairs or one of {sorted(KEY_MAPS)}, found {part!r} "
                              f"in {text!r}")
        out[key.strip()] = role.strip()
    roles = list(out.values())
    for role in ("state", "action"):
        if roles.count(role) > 1:
            raise KeyMapError(f"--key-map: role {role!r} is given to {roles.count(role)} keys in {text!r}")
    if "action" not in roles:
        raise KeyMapError(f"--key-map: no key has the role 'action' in {text!r} (e.g. actions=action)")
    cams = [r for r in roles if r not in ("state", "action")]
    if len(set(cams)) != len(cams):
        raise KeyMapError(f"--key-map: two keys share a camera name in {text!r}")
    return out


def _find(key: str, features: dict) -> str | None:
    for alt in key.split("|"):
        for prefix in PREFIXES:
            if prefix + alt in features:
                return prefix + alt
    return None


def resolve(key_map: dict[str, str], features: dict, camera_dtypes=("video", "image")):
    """-> (camera feature keys, their camera names, state key or None, action key) of `features` (info.json's)."""
    cams, names, state, action = [], [], None, None
    for key, role in key_map.items():
        feat = _find(key, features)
        if feat is None:
            raise KeyMapError(f"--key-map: {key!r} is not a feature of the dataset (it has {sorted(features)})")
        is_cam = features[feat].get("dtype") in camera_dtypes
        if role in ("state", "action"):
            if is_cam:
                raise KeyMapError(f"--key-map: {feat!r} is a camera ({features[feat]['dtype']}), not a {role} vector")
            state, action = (feat, action) if role == "state" else (state, feat)
        else:
            if not is_cam:
                raise KeyMapError(f"--key-map: {feat!r} has dtype {features[feat].get('dtype')!r}, not a camera "
                                  f"({'/'.join(camera_dtypes)}), so it cannot be camera {role!r}")
            cams.append(feat)
            names.append(role)
    return cams, names, state, action
