"""benchmarks/gpu_check.py, the bare-machine GPU check, at toy sizes on the CPU (`--dry-run`) with the simulator and
the data stack made unimportable: the check needs PyTorch, transformers and this repository's files only (on a GPU
machine its wheels come from benchmarks/gpu_check_wheels.sh's folder; docs/scale.md)."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the simulator and this project's data / serving stack (libraries that other libraries only probe for, such as
# pandas or scipy, stay: a finder that refuses them breaks those probes; docs/scale.md has the run in a venv with
# nothing but PyTorch and the wheels)
BLOCKED = ("mujoco", "metaworld", "gymnasium", "robosuite", "libero", "av", "pyarrow", "websockets", "tensorboardX")
RUNNER = """
import importlib.abc, runpy, sys
blocked = set(sys.argv[1].split(","))
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in blocked:
            raise ImportError(f"{name} is not on a bare GPU machine")
sys.meta_path.insert(0, Block())
sys.argv = [sys.argv[2], "--dry-run", "--out", sys.argv[3]]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_dry_run_needs_no_simulator_and_passes_every_step(tmp_path):
    out = tmp_path / "results.json"
    proc = subprocess.run([sys.executable, "-c", RUNNER, ",".join(BLOCKED), str(REPO / "benchmarks" / "gpu_check.py"),
                           str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "gpu_check: all 5 steps passed" in proc.stdout and "| loss bf16 vs fp32 (tiny) |" in proc.stdout
    r = json.loads(out.read_text())
    assert r["2"]["steps"] == 2 and r["2"]["loss_first"] == r["2"]["loss_first"]  # finite, trained on a toy Qwen3-VL
    assert r["3"]["rel_diff"] < 1e-4 and 0 < r["4"]["rel_diff"] < 0.05  # bf16 changes the loss, a little
    assert r["5"]["trajectory"][0] == 1 and r["5"]["median_ms"] > 0


def test_a_failing_step_ends_the_check_with_one_line(tmp_path):
    """A CPU machine without --dry-run: step 1 fails (no CUDA) and nothing after it runs."""
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_check.py")], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith("gpu_check: step 1 (torch and the GPU) failed: StepFailed")
    assert "### [2]" not in proc.stdout
