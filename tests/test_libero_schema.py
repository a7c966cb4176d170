"""Training on a LeRobot LIBERO dataset as users have it, through a key map (`--key-map libero`), not code edits.

Two small synthetic datasets in exactly the published schemas: openpi's LIBERO dataset (LeRobot v2.x: per-episode
parquet with the images as PNG structs under `image` / `wrist_image`, `state` (8), `actions` (7), meta/*.jsonl) and
LeRobot's v3.0 conversion (`observation.images.image` / `observation.images.wrist_image` as mp4, `observation.state`,
`action`, written by the project's v3.0 writer).
"""

import io
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from worldpilot.cli import main
from worldpilot.data.keymap import KeyMapError, parse_key_map
from worldpilot.data.reader import LeRobotDataset
from worldpilot.data.writer import LeRobotWriter

SIDE, TASKS = 32, ["put the black bowl in the basket", "pick up the ketchup and place it in the basket"]


def _frames(ep: int, n: int = 12):
    rng = np.random.default_rng(ep)
    return [{"image": rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
             "wrist_image": rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
             "state": rng.normal(size=8).astype(np.float32), "actions": rng.uniform(-1, 1, 7).astype(np.float32)}
            for _ in range(n)]


def _png(img) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def write_openpi_v2(root):
    """openpi's `physical-intelligence/libero` layout (codebase v2.0): images inside the parquet files."""
    cam = {"dtype": "image", "shape": [SIDE, SIDE, 3], "names": ["height", "width", "channel"]}
    feats = {"image": cam, "wrist_image": cam, "state": {"dtype": "float32", "shape": [8], "names": ["state"]},
             "actions": {"dtype": "float32", "shape": [7], "names": ["actions"]},
             **{k: {"dtype": "int64", "shape": [1], "names": None}
                for k in ("frame_index", "episode_index", "index", "task_index")},
             "timestamp": {"dtype": "float32", "shape": [1], "names": None}}
    info = {"codebase_version": "v2.0", "robot_type": "panda", "fps": 10, "chunks_size": 1000, "total_episodes": 2,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": feats}
    (root / "meta").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                   for i, t in enumerate(TASKS)))
    lines, start = [], 0
    for ep in range(2):
        fr = _frames(ep)
        n = len(fr)
        img = {k: pa.StructArray.from_arrays([pa.array([_png(f[k]) for f in fr], pa.binary()),
                                              pa.array([None] * n, pa.string())], names=["bytes", "path"])
               for k in ("image", "wrist_image")}
        table = pa.table({**img, "state": [f["state"].tolist() for f in fr], "actions": [f["actions"].tolist() for f in fr],
                          "timestamp": pa.array(np.arange(n) / 10, pa.float32()), "frame_index": np.arange(n),
                          "episode_index": np.full(n, ep), "index": np.arange(start, start + n),
                          "task_index": np.full(n, ep)})
        pq.write_table(table, root / f"data/chunk-000/episode_{ep:06d}.parquet")
        lines.append(json.dumps({"episode_index": ep, "tasks": [TASKS[ep]], "length": n}) + "\n")
        start += n
    (root / "meta/episodes.jsonl").write_text("".join(lines))
    return root


def write_lerobot_v3(root):
    """LeRobot's v3.0 LIBERO conversion: `observation.images.*` videos, `observation.state`, `action`."""
    cam = {"dtype": "video", "shape": [SIDE, SIDE, 3], "names": ["height", "width", "rgb"]}
    feats = {"observation.images.image": cam, "observation.images.wrist_image": cam,
             "observation.state": {"dtype": "float32", "shape": [8], "names": None},
             "action": {"dtype": "float32", "shape": [7], "names": None}}
    with LeRobotWriter.create(root, 10, feats, robot_type="panda", codec="libx264") as w:
        for ep in range(2):
            for f in _frames(ep):
                w.add_frame({"observation.images.image": f["image"], "observation.images.wrist_image": f["wrist_image"],
                             "observation.state": f["state"], "action": f["actions"]})
            w.save_episode(TASKS[ep])
    return root


@pytest.fixture(scope="module", params=["openpi-v2", "lerobot-v3"])
def libero(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param) / "libero"
    return (write_openpi_v2 if request.param == "openpi-v2" else write_lerobot_v3)(root)


def test_the_libero_key_map_reads_both_layouts(libero):
    ds = LeRobotDataset(libero, key_map="libero")
    assert ds.camera_names == ["agentview", "wrist"] and ds.camera_keys[0].endswith("image")
    assert (ds.state_dim, ds.action_dim) == (8, 7) and len(ds) == 24
    s = ds[0]
    want = _frames(0)[0]
    assert s["images"].shape == (2, SIDE, SIDE, 3) and s["instruction"] == TASKS[0]
    np.testing.assert_allclose(s["state"], want["state"], atol=1e-6)
    np.testing.assert_allclose(s["actions"][0], want["actions"], atol=1e-6)
    if not ds.camera_keys[0].startswith("observation.images."):  # PNG frames are lossless
        np.testing.assert_array_equal(s["images"][1], want["wrist_image"])
    swapped = LeRobotDataset(libero, key_map="wrist_image=wrist,image=agentview,actions|action=action")
    np.testing.assert_array_equal(swapped[0]["images"][0], s["images"][1])  # the map's order is the views' order
    assert swapped.fingerprint != ds.fingerprint  # another reading of the files: another cache key


def test_train_on_it_and_serve_its_camera_names(libero, tmp_path):
    from worldpilot.runtime.policy import Policy

    args = ["train", "--data", str(libero), "--key-map", "libero", "--preset", "baseline", "--out", str(tmp_path / "r"),
            "--batch-size", "4", "--steps", "2", "--threads", "1", "--no-progress"]
    assert main(args) == 0
    policy = Policy.from_checkpoint(tmp_path / "r")
    assert policy.metadata["camera_names"] == ["agentview", "wrist"] and policy.metadata["action_dim"] == 7
    f = _frames(5)[0]
    out = policy.infer({"agentview": f["image"], "wrist": f["wrist_image"], "state": f["state"],
                        "instruction": TASKS[1]})
    assert out["actions"].shape == (10, 7) and np.isfinite(out["actions"]).all()


def test_bad_key_maps_name_the_key(libero, capsys, tmp_path):
    with pytest.raises(KeyMapError, match="'depth' is not a feature"):
        LeRobotDataset(libero, key_map="image=agentview,depth=wrist,actions|action=action")
    with pytest.raises(KeyMapError, match="not a camera"):
        LeRobotDataset(libero, key_map="state=agentview,actions|action=action")
    with pytest.raises(KeyMapError, match="no key has the role 'action'"):
        parse_key_map("image=agentview")
    with pytest.raises(KeyMapError, match="expected KEY=ROLE"):
        parse_key_map("image")
    code = main(["train", "--data", str(libero), "--key-map", "image=agentview,depth=wrist,actions|action=action",
                 "--preset", "baseline", "--out", str(tmp_path / "never"), "--steps", "1", "--no-progress"])
    assert code != 0 and "'depth' is not a feature" in capsys.readouterr().err  # one line, no stack trace
