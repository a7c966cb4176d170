"""Run-once stages of an experiment (the demo's, the study's): each a set of `worldpilot` commands run side by side,
skipped when it was finished with the same settings, resumed when it was not."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from worldpilot.errors import UserError


def cli(args: list[str]) -> list[str]:
    """The process that runs `worldpilot ARGS` with this Python."""
    return [sys.executable, "-m", "worldpilot.cli", *args]


class Stages:
    """Run-once stages with settings markers: done + same settings -> skip; not done -> run (resuming)."""

    def __init__(self, out: Path, tag: str = "demo"):
        self.out, self.tag = out, tag  # tag: the prefix of the lines it prints
        self.dir = out / ".stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = {}
        tf = out / "timings.json"
        if tf.exists():
            self.timings = json.loads(tf.read_text())

    def made_with(self, name: str) -> dict | None:
        """The settings stage `name` was finished with, None when it was not."""
        marker = self.dir / f"{name}.json"
        return json.loads(marker.read_text())["settings"] if marker.exists() else None

    def done(self, name: str, settings: dict) -> bool:
        old = self.made_with(name)
        if old is None:
            return False
        if old != settings:
            diff = {k: (old.get(k), settings.get(k)) for k in set(old) | set(settings) if old.get(k) != settings.get(k)}
            raise UserError(f"{self.tag}: stage {name!r} in {self.out} was made with other settings {diff} "
                            f"(old, new); use another --out or delete {self.dir / f'{name}.json'} and its output")
        return True

    def mark(self, name: str, settings: dict, seconds: float) -> None:
        from worldpilot.fileio import write_json

        write_json(self.dir / f"{name}.json", {"settings": settings, "seconds": seconds})
        self.timings[name] = round(seconds, 1)
        write_json(self.out / "timings.json", self.timings)

    def run(self, name: str, settings: dict, commands: list) -> None:
        """Run `commands` side by side, one process each; an entry that is a list of commands (a *lane*) runs
        them one after another (e.g. train the WAM, then precompute its priors, while the encoder trains)."""
        if self.done(name, settings):
            print(f"[{self.tag}] {name}: done earlier ({self.timings.get(name, '?')} s), skipped", flush=True)
            return
        lanes = [c if c and isinstance(c[0], list) else [c] for c in commands]
        print(f"[{self.tag}] {name}: {' & '.join(' ; '.join(' '.join(c) for c in lane) for lane in lanes)}",
              flush=True)
        t0 = time.time()
        env = {**os.environ, "OMP_NUM_THREADS": "1"}

        def lane_code(lane: list[list[str]]) -> int:
            for c in lane:
                code = subprocess.Popen(cli(c), env=env).wait()
                if code:
                    return code
            return 0

        with ThreadPoolExecutor(len(lanes)) as pool:
            codes = list(pool.map(lane_code, lanes))
        if any(codes):
            raise UserError(f"{self.tag}: stage {name!r} failed (exit codes {codes}); fix the cause and re-run the "
                            "same command: finished stages are skipped and this one resumes")
        self.mark(name, settings, time.time() - t0)
