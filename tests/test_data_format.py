"""LeRobot v3.0 writer -> reader: round trips, the on-disk schema, crash safety, resume, bad files."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from worldpilot.data.reader import DatasetError, LeRobotDataset, decode_video
from worldpilot.data.writer import LeRobotWriter

H = 32
CAMS = ("observation.images.agentview", "observation.images.wrist")
FEATURES = {
    CAMS[0]: {"dtype": "video", "shape": (H, H, 3)},
    CAMS[1]: {"dtype": "video", "shape": (H, H, 3)},
    "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"s{i}" for i in range(6)]},
    "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]},
}
TASKS = ["pick up the red cube", "push the blue disc to the left", "open the drawer"]


def _image(ep: int, t: int, cam: int) -> np.ndarray:
    """Smooth, moving images: what a video codec is meant for."""
    yy, xx = np.mgrid[0:H, 0:H]
    img = np.empty((H, H, 3), np.uint8)
    img[..., 0] = 120 + 60 * np.sin(xx / 5 + 0.3 * t + cam)
    img[..., 1] = 100 + 50 * np.cos(yy / 6 - 0.2 * t + ep)
    img[..., 2] = 60 + 40 * cam
    return img


def _episodes(n: int, seed: int = 0):
    """[(frames, task)], the raw material of n episodes of 8..13 frames."""
    rng = np.random.default_rng(seed)
    out = []
    for ep in range(n):
        frames = [{CAMS[0]: _image(ep, t, 0), CAMS[1]: _image(ep, t, 1),
                   "observation.state": rng.normal(size=6).astype(np.float32),
                   "action": rng.uniform(-1, 1, 4).astype(np.float32)} for t in range(8 + ep % 6)]
        out.append((frames, TASKS[ep % len(TASKS)]))
    return out


def _write(writer, episodes):
    for frames, task in episodes:
        for f in frames:
            writer.add_frame(f)
        writer.save_episode(task)


def _check_matches(ds, episodes, exact_images: bool):
    assert len(ds.episodes) == len(episodes)
    assert ds.num_frames == len(ds) == sum(len(f) for f, _ in episodes)
    for ep, (frames, task) in zip(ds.episodes, episodes):
        assert ep["task"] == task and ep["length"] == len(frames) and ep["to"] - ep["from"] == len(frames)
        for t, f in enumerate(frames):
            s = ds[ep["from"] + t]
            assert s["instruction"] == task and s["frame_index"] == t and s["index"] == ep["from"] + t
            np.testing.assert_array_equal(s["state"], f["observation.state"])
            np.testing.assert_array_equal(s["actions"][0], f["action"])
            want = np.stack([f[CAMS[0]], f[CAMS[1]]])
            err = np.abs(s["images"].astype(int) - want.astype(int))
            if exact_images:
                assert err.max() == 0
            else:
                assert err.mean() < 4.0, f"lossy video drifted: mean abs error {err.mean():.2f}"


@pytest.fixture(scope="module")
def video_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("video") / "ds"
    episodes = _episodes(7)
    with LeRobotWriter.create(root, fps=10, features=FEATURES, flush_every=3) as w:
        _write(w, episodes)
    return root, episodes


def test_video_round_trip(video_ds):
    root, episodes = video_ds
    ds = LeRobotDataset(root, action_horizon=5)
    assert ds.camera_keys == list(CAMS) and (ds.state_dim, ds.action_dim, ds.fps) == (6, 4, 10)
    _check_matches(ds, episodes, exact_images=False)
    # finalize merged the three flushes back into file-000 of each kind
    assert sorted(p.name for p in (root / "data/chunk-000").iterdir()) == ["file-000.parquet"]
    assert sorted(p.name for p in (root / f"videos/{CAMS[0]}/chunk-000").iterdir()) == ["file-000.mp4"]


def test_action_chunk_padding_and_future_index(video_ds):
    root, episodes = video_ds
    ds = LeRobotDataset(root, action_horizon=5)
    ep = ds.episodes[2]
    last = ep["to"] - 1
    acts = np.stack([f["action"] for f in episodes[2][0]])
    s = ds[last - 1]  # two real steps, then the last action repeated
    np.testing.assert_array_equal(s["action_mask"], [True, True, False, False, False])
    np.testing.assert_array_equal(s["actions"], acts[[-2, -1, -1, -1, -1]])
    assert ds.future_frame_index(ep["from"], 3) == ep["from"] + 3
    assert ds.future_frame_index(last - 1, 10) == last
    assert ds.frame_images(last).shape == (2, H, H, 3)


def test_timestamps_stats_and_fingerprint(video_ds):
    root, episodes = video_ds
    data = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pandas()
    np.testing.assert_allclose(data["timestamp"], data["frame_index"] / 10, atol=1e-6)
    assert (data.groupby("episode_index")["timestamp"].min() == 0).all()
    np.testing.assert_array_equal(data["index"], np.arange(len(data)))
    ds = LeRobotDataset(root)
    acts = np.concatenate([np.stack([f["action"] for f in frames]) for frames, _ in episodes])
    np.testing.assert_allclose(ds.stats["action"]["mean"], acts.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ds.stats["action"]["q99"], np.quantile(acts, 0.99, axis=0), rtol=1e-5, atol=1e-6)
    assert ds.stats["action"]["count"][0] == len(acts)
    img = ds.stats[CAMS[0]]
    assert img["mean"].shape == (3, 1, 1) and 0 <= img["min"].min() <= img["max"].max() <= 1
    raw = np.stack([f[CAMS[0]] for frames, _ in episodes for f in frames]) / 255.0
    np.testing.assert_allclose(img["mean"].reshape(3), raw.mean((0, 1, 2)), atol=1e-5)
    assert LeRobotDataset(root).fingerprint == ds.fingerprint and len(ds.fingerprint) == 16


def test_schema_matches_lerobot_v3(video_ds):
    root, _ = video_ds
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["chunks_size"] == 1000
    assert (info["total_episodes"], info["total_tasks"], info["splits"]) == (7, 3, {"train": "0:7"})
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    cam = info["features"][CAMS[0]]
    assert cam["dtype"] == "video" and cam["shape"] == [H, H, 3] and cam["names"] == ["height", "width", "channels"]
    assert cam["info"]["video.codec"] == "av1" and cam["info"]["video.pix_fmt"] == "yuv420p"
    assert info["features"]["action"]["names"] == ["dx", "dy", "dz", "grip"]

    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    assert schema.names == ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index",
                            "task_index"]
    assert schema.field("action").type.equals(pa.list_(pa.float32(), 4))
    assert schema.field("timestamp").type == pa.float32() and schema.field("task_index").type == pa.int64()

    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert tasks.index.name == "task" and list(tasks.index) == TASKS
    assert tasks["task_index"].dtype == np.int64 and int(tasks.loc[TASKS[1]].task_index) == 1

    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    for col, typ in [("episode_index", pa.int64()), ("tasks", pa.list_(pa.string())), ("length", pa.int64()),
                     ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64()),
                     ("dataset_from_index", pa.int64()), ("dataset_to_index", pa.int64()),
                     (f"videos/{CAMS[1]}/from_timestamp", pa.float64()), (f"videos/{CAMS[1]}/file_index", pa.int64()),
                     ("stats/action/mean", pa.list_(pa.float64())), ("stats/action/count", pa.list_(pa.int64())),
                     ("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64())]:
        assert eps.schema.field(col).type.equals(typ), col
    rows = eps.to_pylist()
    assert rows[3][f"videos/{CAMS[0]}/from_timestamp"] == pytest.approx(sum(r["length"] for r in rows[:3]) / 10)
    assert np.asarray(rows[0][f"stats/{CAMS[0]}/mean"]).shape == (3, 1, 1)
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def test_image_mode_round_trip_is_exact(tmp_path):
    episodes = _episodes(4)
    with LeRobotWriter.create(tmp_path / "ds", fps=10, features=FEATURES, use_videos=False, flush_every=2) as w:
        _write(w, episodes)
    assert not (tmp_path / "ds/videos").exists()
    schema = pq.read_schema(tmp_path / "ds/data/chunk-000/file-000.parquet")
    assert schema.field(CAMS[0]).type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    _check_matches(LeRobotDataset(tmp_path / "ds"), episodes, exact_images=True)


def test_h264_codec_and_camera_selection(tmp_path):
    episodes = _episodes(2)
    with LeRobotWriter.create(tmp_path / "ds", fps=10, features=FEATURES, codec="libx264") as w:
        _write(w, episodes)
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"][CAMS[0]]["info"]["video.codec"] == "h264"
    ds = LeRobotDataset(tmp_path / "ds", camera_keys=["wrist"], episodes=[1])
    assert ds.camera_keys == [CAMS[1]] and len(ds) == len(episodes[1][0])
    s = ds[0]
    assert s["images"].shape == (1, H, H, 3) and s["episode_index"] == 1 and s["index"] == len(episodes[0][0])
    assert np.abs(s["images"][0].astype(int) - episodes[1][0][0][CAMS[1]]).mean() < 4.0


def test_unflushed_episodes_are_lost_but_finished_ones_readable_and_resume(tmp_path):
    root, episodes = tmp_path / "ds", _episodes(9)
    w = LeRobotWriter.create(root, fps=10, features=FEATURES, flush_every=3)
    _write(w, episodes[:5])  # 3 flushed, 2 only in memory: then the process "dies"
    w.add_frame(episodes[5][0][0])
    del w
    ds = LeRobotDataset(root)
    _check_matches(ds, episodes[:3], exact_images=False)
    w = LeRobotWriter.open(root, flush_every=3)
    assert w.num_episodes == 3
    _write(w, episodes[3:])
    w.finalize()
    _check_matches(LeRobotDataset(root), episodes, exact_images=False)


def test_interrupted_flush_is_ignored_then_cleaned(tmp_path, monkeypatch):
    root, episodes = tmp_path / "ds", _episodes(6)
    w = LeRobotWriter.create(root, fps=10, features=FEATURES, flush_every=2)
    _write(w, episodes[:2])
    real_commit = LeRobotWriter._commit

    def crash_before_info(self):  # the episode metadata lands, info.json (the commit point) does not
        pq.write_table(pa.Table.from_pylist(self.episodes), root / "meta/episodes/chunk-000/file-000.parquet")
        raise KeyboardInterrupt

    monkeypatch.setattr(LeRobotWriter, "_commit", crash_before_info)
    with pytest.raises(KeyboardInterrupt):
        _write(w, episodes[2:4])
    monkeypatch.setattr(LeRobotWriter, "_commit", real_commit)
    assert (root / "data/chunk-000/file-001.parquet").exists()  # written but not committed
    _check_matches(LeRobotDataset(root), episodes[:2], exact_images=False)

    w = LeRobotWriter.open(root)
    assert w.num_episodes == 2 and not (root / "data/chunk-000/file-001.parquet").exists()
    _write(w, episodes[2:])
    w.finalize()
    _check_matches(LeRobotDataset(root), episodes, exact_images=False)


def test_hard_kill_keeps_flushed_episodes(tmp_path):
    """A real crash: the child process dies with os._exit in the middle of recording."""
    root = tmp_path / "ds"
    script = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(__file__.rsplit('/', 1)[0])!r})
        from test_data_format import FEATURES, _episodes, _write
        from worldpilot.data.writer import LeRobotWriter
        w = LeRobotWriter.create({str(root)!r}, fps=10, features=FEATURES, flush_every=2)
        _write(w, _episodes(5))
        os._exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    _check_matches(LeRobotDataset(root), _episodes(4), exact_images=False)
    with LeRobotWriter.create(root, fps=10, features=FEATURES, resume=True) as w:
        assert w.num_episodes == 4


def test_resume_after_finalize_keeps_old_frames_bit_exact(video_ds, tmp_path):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(video_ds[0], root)
    before, _ = decode_video(root / f"videos/{CAMS[0]}/chunk-000/file-000.mp4")
    more = _episodes(9)[7:]
    with LeRobotWriter.open(root) as w:
        _write(w, more)
    after, _ = decode_video(root / f"videos/{CAMS[0]}/chunk-000/file-000.mp4")
    np.testing.assert_array_equal(after[: len(before)], before)  # remuxed, not re-encoded
    _check_matches(LeRobotDataset(root), video_ds[1] + more, exact_images=False)


def test_create_refuses_existing_dataset_and_mismatched_resume(video_ds):
    root, _ = video_ds
    with pytest.raises(FileExistsError):
        LeRobotWriter.create(root, fps=10, features=FEATURES)
    with pytest.raises(DatasetError, match="fps"):
        LeRobotWriter.create(root, fps=20, features=FEATURES, resume=True)


def test_bad_files_raise_dataset_error_naming_the_file(video_ds, tmp_path):
    import shutil

    def broken(rel: str, damage) -> str:
        root = tmp_path / rel.replace("/", "_")
        shutil.copytree(video_ds[0], root)
        path = root / rel
        damage(path)
        return str(path)

    half = lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    garble = lambda p: p.write_bytes(b"\x00garbage" * 64 + p.read_bytes()[512:])
    for rel, damage in [("data/chunk-000/file-000.parquet", half), (f"videos/{CAMS[1]}/chunk-000/file-000.mp4", half),
                        (f"videos/{CAMS[0]}/chunk-000/file-000.mp4", garble), ("meta/info.json", half),
                        ("meta/tasks.parquet", half), ("meta/episodes/chunk-000/file-000.parquet", garble)]:
        path = broken(rel, damage)
        with pytest.raises(DatasetError) as err:
            LeRobotDataset(path[: -len(rel)])
        assert path in str(err.value), (rel, str(err.value))


def test_reads_v21_layout(tmp_path):
    """A LeRobot v2.1 dataset: per-episode parquet + mp4, meta/*.jsonl."""
    from worldpilot.data.writer import encode_video

    root, episodes = tmp_path / "v21", _episodes(2)
    info = {"codebase_version": "v2.1", "fps": 10, "chunks_size": 1000, "total_episodes": 2,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": {k: {**v, "shape": list(v["shape"])} for k, v in FEATURES.items()}}
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                   for i, t in enumerate(TASKS)))
    start, lines = 0, []
    for ep, (frames, task) in enumerate(episodes):
        n = len(frames)
        lines.append(json.dumps({"episode_index": ep, "tasks": [task], "length": n}) + "\n")
        table = pa.table({"observation.state": [f["observation.state"].tolist() for f in frames],
                          "action": [f["action"].tolist() for f in frames],
                          "timestamp": pa.array(np.arange(n) / 10, pa.float32()), "frame_index": np.arange(n),
                          "episode_index": np.full(n, ep), "index": np.arange(start, start + n),
                          "task_index": np.full(n, TASKS.index(task))})
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / f"data/chunk-000/episode_{ep:06d}.parquet")
        for cam in CAMS:
            encode_video(root / f"videos/chunk-000/{cam}/episode_{ep:06d}.mp4", np.stack([f[cam] for f in frames]),
                         10, "libx264")
        start += n
    (root / "meta/episodes.jsonl").write_text("".join(lines))
    ds = LeRobotDataset(root)
    _check_matches(ds, episodes, exact_images=False)
    assert "action" in ds.stats  # no stats file: computed from the data


def test_interrupted_commit_is_completed_on_exit(tmp_path, monkeypatch):
    """Ctrl-C inside a commit: leaving the `with` block commits the flushed episodes after all."""
    root, episodes = tmp_path / "ds", _episodes(4)
    real_commit, calls = LeRobotWriter._commit, []

    def interrupted_once(self):
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        real_commit(self)

    monkeypatch.setattr(LeRobotWriter, "_commit", interrupted_once)
    with pytest.raises(KeyboardInterrupt), LeRobotWriter.create(root, fps=10, features=FEATURES, flush_every=4) as w:
        _write(w, episodes)
    _check_matches(LeRobotDataset(root), episodes, exact_images=False)
