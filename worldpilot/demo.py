"""`worldpilot demo`: the whole chain on the embedded default, World Pilot against its baseline.

collect demonstrations and the WAM's visually randomized corpus -> render the grounding set -> pretrain
the image-language encoder, and side by side train the WAM and precompute its prior cache -> train
`baseline` and `full` from the same pretrained encoder (side by side, one core each) -> evaluate both on
the unperturbed suite and the 7 perturbation axes, on the same episodes -> print the side-by-side table,
the paired difference, per-task success and `wam-only` (the WAM's own trajectory executed).

Every stage runs as its own process (so memory is returned between stages), shows its progress, is
skipped when its output exists and was made with the same settings, and resumes after a crash.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path


@dataclass(frozen=True)
class DemoPreset:
    demos: int  # expert demonstrations (the VLA's and the WAM's action post-training data)
    corpus: int  # visually randomized action-free episodes (the WAM's "video pretraining")
    wam_steps: int  # total over the WAM's three phases (VAE, pretraining, action post-training)
    policy_steps: int
    batch_size: int
    eval_episodes: int  # per group and level
    eval_workers: int = 2
    eval_envs: int = 8  # envs a worker steps in lockstep (the policy's batch)
    videos: int = 4
    lr: float = 5e-4
    eval_max_steps: int | None = None  # cap on episode length (smoke only: untrained policies run to the limit)
    scenes: int = 40000  # grounding set for pretraining the encoder
    encoder_steps: int = 2500
    wam_only_episodes: int = 14  # per level of the unperturbed group (x 5 levels)


PRESETS = {
    # <= 3 minutes: every stage runs end to end on tiny amounts; the numbers mean nothing
    "smoke": DemoPreset(demos=8, corpus=4, wam_steps=20, policy_steps=30, batch_size=8, eval_episodes=1,
                        videos=1, eval_max_steps=15, scenes=2000, encoder_steps=20, wam_only_episodes=1),
    # <= 30 minutes on a 2-core CPU
    "default": DemoPreset(demos=490, corpus=80, wam_steps=1900, policy_steps=3500, batch_size=64,
                          eval_episodes=20),
    # the longer recipe (<= 2 h on a 2-core CPU): twice the demonstrations and grounding scenes, ~4x the steps
    "long": DemoPreset(demos=980, corpus=160, wam_steps=4000, policy_steps=12000, batch_size=64, eval_episodes=20,
                       scenes=100000, encoder_steps=8000),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="demo size")
    p.add_argument("--out", default="runs/demo", help="output directory (re-use it to resume or skip stages)")
    p.add_argument("--policies", default="baseline,full", help="presets to train and compare")
    p.add_argument("--seed", type=int, default=0)


class Stages:
    """Run-once stages with settings markers: done + same settings -> skip; not done -> run (resuming)."""

    def __init__(self, out: Path):
        self.out = out
        self.dir = out / ".stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = {}
        tf = out / "timings.json"
        if tf.exists():
            self.timings = json.loads(tf.read_text())

    def done(self, name: str, settings: dict) -> bool:
        marker = self.dir / f"{name}.json"
        if not marker.exists():
            return False
        old = json.loads(marker.read_text())["settings"]
        if old != settings:
            diff = {k: (old.get(k), settings.get(k)) for k in set(old) | set(settings) if old.get(k) != settings.get(k)}
            raise SystemExit(f"demo: stage {name!r} in {self.out} was made with other settings {diff} "
                             f"(old, new); use another --out or delete {marker} and its output")
        return True

    def mark(self, name: str, settings: dict, seconds: float) -> None:
        (self.dir / f"{name}.json").write_text(json.dumps({"settings": settings, "seconds": seconds}))
        self.timings[name] = round(seconds, 1)
        (self.out / "timings.json").write_text(json.dumps(self.timings, indent=2))

    def run(self, name: str, settings: dict, commands: list) -> None:
        """Run `commands` side by side, one process each; an entry that is a list of commands (a *lane*) runs
        them one after another (e.g. train the WAM, then precompute its priors, while the encoder trains)."""
        if self.done(name, settings):
            print(f"[demo] {name}: done earlier ({self.timings.get(name, '?')} s), skipped", flush=True)
            return
        lanes = [c if c and isinstance(c[0], list) else [c] for c in commands]
        print(f"[demo] {name}: {' & '.join(' ; '.join(' '.join(c) for c in lane) for lane in lanes)}", flush=True)
        t0 = time.time()
        env = {**os.environ, "OMP_NUM_THREADS": "1"}

        def lane_code(lane: list[list[str]]) -> int:
            for c in lane:
                code = subprocess.Popen([sys.executable, "-m", "worldpilot.cli", *c], env=env).wait()
                if code:
                    return code
            return 0

        with ThreadPoolExecutor(len(lanes)) as pool:
            codes = list(pool.map(lane_code, lanes))
        if any(codes):
            raise SystemExit(f"demo: stage {name!r} failed (exit codes {codes}); fix the cause and re-run the same "
                             "command: finished stages are skipped and this one resumes")
        self.mark(name, settings, time.time() - t0)


def run(args) -> int:
    pr = PRESETS[args.preset]
    out = Path(args.out)
    st = Stages(out)
    policies = [p for p in args.policies.split(",") if p]
    demos, corpus, wam, priors = out / "data/demos", out / "data/corpus", out / "wam", out / "priors"
    enc = out / "encoder"
    t_start = time.time()
    base = {"preset": args.preset, "seed": args.seed, **asdict(pr)}

    st.run("collect-demos", {"episodes": pr.demos, "seed": args.seed},
           [["collect", "--suite", "tabletop", "--episodes", str(pr.demos), "--out", str(demos),
             "--seed", str(args.seed)]])
    st.run("collect-corpus", {"episodes": pr.corpus, "seed": args.seed},
           [["collect", "--suite", "tabletop", "--episodes", str(pr.corpus), "--out", str(corpus), "--randomize",
             "visual", "--seed", str(args.seed + 1000)]])
    enc_cmd = ["pretrain-encoder", "--out", str(enc), "--scenes", str(pr.scenes), "--steps", str(pr.encoder_steps),
               "--seed", str(args.seed), "--threads", "1"]
    st.run("grounding-set", {"scenes": pr.scenes, "seed": args.seed},
           [[*enc_cmd, "--steps", "0", "--workers", "2"]])  # --steps 0: render the set only, on both cores
    resume_wam = ["--resume"] if (wam / "train_state").exists() else []
    # the encoder is the long pole (one core); on the other core the WAM trains, then computes the prior cache
    st.run("encoder+wam+priors", {"scenes": pr.scenes, "encoder_steps": pr.encoder_steps,
                                  "wam_steps": pr.wam_steps, "seed": args.seed},
           [[*enc_cmd, "--workers", "1"],
            [["train-wam", "--data", str(demos), "--pretrain-data", str(corpus), "--out", str(wam),
              "--steps", str(pr.wam_steps), "--seed", str(args.seed), "--threads", "1", *resume_wam],
             ["precompute", "--wam", str(wam), "--data", str(demos), "--out", str(priors)]]])

    train_cmds = []
    for name in policies:
        run_dir = out / "runs" / name
        resume = ["--resume"] if (run_dir / "state" / "state.json").exists() else []
        train_cmds.append(["train", "--data", str(demos), "--priors", str(priors), "--wam", str(wam),
                           "--preset", name, "--out", str(run_dir), "--steps", str(pr.policy_steps),
                           "--batch-size", str(pr.batch_size), "--lr", str(pr.lr), "--seed", str(args.seed),
                           "--threads", "1", "--save-every", str(max(50, pr.policy_steps // 10)),
                           "--encoder", str(enc), *resume])
    st.run("train-policies", {**base, "policies": policies}, train_cmds)
    st.run("wam-only", {"wam": str(wam)},
           [["train", "--data", str(demos), "--priors", str(priors), "--wam", str(wam), "--preset", "wam-only",
             "--out", str(out / "runs" / "wam-only"), "--quiet"]])

    for name in policies:
        st.run(f"eval-{name}", {**base, "policy": name},
               [["eval", "--checkpoint", str(out / "runs" / name), "--suite", "tabletop", "--wam", str(wam),
                 "--out", str(out / "eval" / name), "--episodes", str(pr.eval_episodes),
                 "--workers", str(pr.eval_workers), "--envs-per-worker", str(pr.eval_envs), "--videos", str(pr.videos),
                 *(["--max-steps", str(pr.eval_max_steps)] if pr.eval_max_steps else [])]])

    st.run("eval-wam-only", {**base, "policy": "wam-only"},
           [["eval", "--checkpoint", str(out / "runs" / "wam-only"), "--suite", "tabletop", "--wam", str(wam),
             "--out", str(out / "eval" / "wam-only"), "--axes", "", "--episodes", str(pr.wam_only_episodes),
             "--workers", str(pr.eval_workers), "--envs-per-worker", str(pr.eval_envs), "--videos", "0",
             *(["--max-steps", str(pr.eval_max_steps)] if pr.eval_max_steps else [])]])

    summary = _summary(out, policies, args.preset, st.timings, time.time() - t_start)
    (out / "summary.md").write_text(summary)
    print("\n" + summary)
    print(f"files: {out}/summary.md, {out}/eval/<preset>/(results.json, table.md, *.png, videos/), "
          f"{out}/runs/<preset>/checkpoint, {out}/wam, {out}/priors")
    return 0


def _summary(out: Path, policies: list[str], preset: str, timings: dict, seconds: float) -> str:
    from worldpilot.eval import report

    results = [json.loads((out / "eval" / n / "results.json").read_text()) for n in policies]
    parts = [f"# World Pilot demo ({preset})\n", report.comparison_table(results)]
    if len(policies) >= 2:
        recs = [[json.loads(ln) for ln in (out / "eval" / n / "episodes.jsonl").read_text().splitlines() if ln.strip()]
                for n in policies[:2]]
        diff = report.paired_difference(recs[1], recs[0])
        parts.append("Paired difference on the same episodes (points, 95 % bootstrap interval over episodes):\n\n"
                     + report.paired_markdown(diff, policies[1], policies[0]) + "\n")
    wo = out / "eval" / "wam-only" / "results.json"
    extra = [json.loads(wo.read_text())] if wo.exists() else []
    parts.append("Unperturbed success per task, % (episodes):\n\n"
                 + report.task_table(results + extra, policies + ["wam-only"] * len(extra)))
    enc = out / "encoder" / "encoder.json"
    if enc.exists():
        m = json.loads(enc.read_text())["metrics"]
        parts.append(f"Pretrained encoder, held-out grounding accuracy: agentview target {m['agentview_target']}, "
                     f"goal {m['agentview_goal']}, wrist target {m['wrist_target']}.\n")
    timing = "\n".join(f"| {k} | {v:.0f} s |" for k, v in timings.items())
    parts.append(f"| stage | time |\n| --- | ---: |\n{timing}\n| total (this invocation) | {seconds:.0f} s |\n")
    return "\n".join(parts)
