"""--device on eval and serve: resolved once, a device this machine lacks refused in one line."""

import pytest
import torch

from worldpilot.cli import main
from worldpilot.runtime.policy import DeviceError, resolve_device


def test_resolve_device():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(DeviceError, match="--device: expected cpu, cuda, cuda:N, mps or auto, found 'gpu0'"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match="no CUDA device"):
            resolve_device("cuda:0")
    else:
        with pytest.raises(DeviceError, match="CUDA device\\(s\\), numbered from 0"):
            resolve_device(f"cuda:{torch.cuda.device_count()}")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_eval_refuses_a_missing_device_before_any_episode(tmp_path, capsys):
    ckpt = tmp_path / "run"
    ckpt.mkdir()  # the device is checked before the checkpoint is opened by any worker
    code = main(["eval", "--checkpoint", str(ckpt), "--out", str(tmp_path / "eval"), "--device", "cuda",
                 "--episodes", "1", "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert "--device cuda: this machine has no CUDA device" in err
    assert not (tmp_path / "eval" / "episodes.jsonl").exists()
