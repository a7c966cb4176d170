"""`worldpilot study --grid smoke`: shared stages, two cells trained and evaluated, the report; a re-run skips all."""

import json

from worldpilot.cli import main


def test_study_smoke_grid_end_to_end_then_resume(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["study", "--grid", "smoke", "--out", str(out)]) == 0
    data = json.loads((out / "study.json").read_text())
    assert sorted(data["cells"]) == ["baseline", "full"] and data["seeds"] == [0]
    for name, sm in data["cells"].items():
        res = json.loads((out / "cells" / f"{name}_s0" / "eval" / "results.json").read_text())
        assert sm["id"]["episodes"] == res["groups"]["id"]["episodes"] == 5
        assert sm["total"]["episodes"] == res["total"]["episodes"] == 35
        assert sm["total"]["successes"] == res["total"]["successes"]
        cfg = json.loads((out / "cells" / f"{name}_s0" / "run" / "checkpoint" / "config.json").read_text())
        assert cfg["model"]["preset"] == name and cfg["step"] == 20
    md = (out / "study.md").read_text()
    assert "## Table 1: against executing the WAM itself" in md and "| full |" in md and "84.7" in md  # the paper's
    # a table appears for a row of its own: tables 2-5 would repeat table 1's two rows, as if their ablations ran
    assert "## Table 2" not in md and "## Table 4" not in md and "## Controls" not in md and md.count("| full |") == 1
    assert "Total − baseline, paired" in md
    assert "## The paper's orderings, tested" in md and "| full > baseline |" in md
    assert [(o["a"], o["b"]) for o in data["orderings"]] == [("full", "baseline")]
    assert data["orderings"][0]["verdict"] in ("reproduces", "refuted", "within noise")
    assert data["history"][0]["cells_run"] == 2 and data["history"][0]["seconds"] > 0
    capsys.readouterr()
    res = tmp_path / "results"  # every stage and cell is skipped now; the export is written
    assert main(["study", "--grid", "smoke", "--out", str(out), "--results", str(res)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("skipped") == 2 and "2 of 2 cells done earlier; running 0" in printed
    history = json.loads((out / "history.json").read_text())
    assert [h["cells_run"] for h in history] == [2, 0]
    again = json.loads((out / "study.json").read_text())  # the study's time: the invocation that ran the cells
    assert again["seconds"] == history[0]["seconds"] and again["cells"] == data["cells"]

    # the export holds no checkpoint, states the commands, and rebuilds the same report from its slim episodes
    run = json.loads((res / "run.json").read_text())
    assert run["command"].startswith("worldpilot study --grid smoke") and run["machine"]["cpus"] >= 1
    assert run["git"] and run["sizes"]["policy_steps"] == 20 and "data" in run["shared_stages_s"]
    cell = json.loads((res / "cells" / "full_s0" / "cell.json").read_text())
    assert [c[1] for c in cell["commands"]] == ["train", "eval"] and "--resume" not in cell["commands"][0]
    assert cell["train_s"] > 0 and cell["eval_s"] > 0
    assert not list(res.rglob("*.safetensors"))
    episode = json.loads((res / "cells" / "full_s0" / "episodes.jsonl").read_text().splitlines()[0])
    assert "timing" not in episode and {"key", "group", "success"} <= set(episode)
    assert cell["inputs"]["commands"][0][0] == "train" and "OUT/cells/full_s0/run" in cell["inputs"]["commands"][0]
    assert any(k.endswith("model.safetensors") for k in cell["inputs"]["files"])  # the WAM's weights, by sha256
    (res / "study.md").unlink()
    assert main(["study", "--grid", "smoke", "--out", str(res), "--report-only"]) == 0
    assert (res / "study.md").read_text() == md  # the same tables and paired intervals from the slim files

    # a new checkout has only the committed export: its cells come back from it and nothing is run again
    import shutil

    shutil.rmtree(out / "cells")
    (out / "history.json").unlink()
    capsys.readouterr()
    assert main(["study", "--grid", "smoke", "--out", str(out), "--results", str(res)]) == 0
    printed = capsys.readouterr().out
    assert "restored 2 finished cells" in printed and "2 of 2 cells done earlier; running 0" in printed
    back = json.loads((out / "study.json").read_text())
    assert back["cells"] == data["cells"] and back["history"][0]["cells_run"] == 2  # the earlier wall time counts


def test_an_exported_cell_comes_back_only_with_the_same_commands_and_weights(tmp_path):
    from worldpilot.experiments.study_export import EVAL_FILES, cell_inputs, restore_cells

    out, dest = tmp_path / "study", tmp_path / "results"
    weights = tmp_path / "wam"
    weights.mkdir()
    (weights / "model.safetensors").write_bytes(b"one")
    cmds = [["train", "--out", str(out / "cells" / "full_s0" / "run")]]
    inputs = cell_inputs(out, cmds, [weights])
    assert inputs["commands"] == [["train", "--out", "OUT/cells/full_s0/run"]]
    d = dest / "cells" / "full_s0"
    d.mkdir(parents=True)
    for f in (*EVAL_FILES, "episodes.jsonl"):
        (d / f).write_text("{}")
    (d / "cell.json").write_text(json.dumps({"commands": cmds, "inputs": inputs}))
    (weights / "model.safetensors").write_bytes(b"two")  # another WAM now: the cell is not this grid's
    assert restore_cells(out, dest, {"full_s0": cell_inputs(out, cmds, [weights])}) == []
    other = cell_inputs(tmp_path / "elsewhere", [["train", "--out", str(tmp_path / "elsewhere/cells/full_s0/run")]],
                        [])
    assert restore_cells(out, dest, {"full_s0": other}) == []  # other weights (none)
    (weights / "model.safetensors").write_bytes(b"one")
    assert restore_cells(out, dest, {"full_s0": cell_inputs(out, cmds, [weights])}) == ["full_s0"]
    assert (out / "cells" / "full_s0" / "eval" / "results.json").is_file()
    assert restore_cells(out, dest, {"full_s0": inputs}) == []  # already there


def test_the_breadth_grid_trains_baseline_at_breadth_on_the_clean_and_the_randomized_demos(tmp_path):
    """The data-breadth control keeps the clean demonstrations every row has and adds the randomized ones
    (`train --extra-data`), with no WAM; `latent@demos-only-wam` steers `latent` by the demonstrations-only WAM; an
    `...-encoder` cell trains on the encoder the study pretrained instead of the shipped one."""
    import argparse

    from worldpilot.experiments.demo import PRETRAINED_ENCODER
    from worldpilot.experiments.study import GRIDS, _cell_commands
    from worldpilot.train.trainer import add_arguments, run_from_args

    paper = {c.name: c for c in GRIDS["paper-v1"].cells}
    cells, sizes = GRIDS["breadth-v1"].cells, GRIDS["breadth-v1"].sizes
    by_name = {c.name: c for c in cells}
    assert "baseline@randomized" not in by_name and "baseline@breadth" not in paper
    train, ev = _cell_commands(tmp_path, by_name["baseline@breadth"], 0, sizes, record=True)
    assert train[0] == "train" and ev[0] == "eval"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    job = run_from_args(parser.parse_args(train[1:]))
    assert job.data == str(tmp_path / "data" / "demos")
    assert job.extra_data == (str(tmp_path / "data" / "demos-randomized"),)
    assert (job.preset, job.priors, job.wam) == ("baseline", None, None)
    assert job.feature_cache == str(tmp_path / "features")
    plain = run_from_args(parser.parse_args(_cell_commands(tmp_path, by_name["baseline"], 0, sizes, True)[0][1:]))
    assert plain.extra_data == () and plain.data == job.data and plain.model.encoder == str(PRETRAINED_ENCODER)
    latent = run_from_args(parser.parse_args(
        _cell_commands(tmp_path, paper["latent@demos-only-wam"], 0, sizes, True)[0][1:]))
    assert latent.preset == "latent" and latent.priors == str(tmp_path / "priors" / "demos-only")
    assert latent.extra_data == ()
    appearance = run_from_args(parser.parse_args(
        _cell_commands(tmp_path, by_name["baseline@appearance"], 0, sizes, True)[0][1:]))
    assert appearance.extra_data == (str(tmp_path / "data" / "demos-appearance"),) and appearance.priors is None
    assert appearance.model.encoder == str(PRETRAINED_ENCODER)
    for name, extra in (("baseline@appearance-encoder", ()),
                        ("baseline@appearance+encoder", (str(tmp_path / "data" / "demos-appearance"),))):
        enc = run_from_args(parser.parse_args(_cell_commands(tmp_path, by_name[name], 0, sizes, True)[0][1:]))
        assert enc.model.encoder == str(tmp_path / "encoders" / "appearance") and enc.extra_data == extra, name
        assert enc.priors is None and enc.data == job.data


def test_the_appearance_demonstrations_are_their_own_shared_stage(tmp_path, monkeypatch):
    """A grid with `baseline@appearance` collects the demonstrations again under randomize=appearance, in a stage
    of its own (a study directory made before it keeps its `data` stage); a grid without it does not."""
    from worldpilot.experiments import study

    ran = []
    monkeypatch.setattr(study.Stages, "run", lambda self, name, settings, commands: ran.append((name, commands)))
    cells, sizes = study.GRIDS["breadth-v1"].cells, study.GRIDS["breadth-v1"].sizes
    plain = [c for c in cells if c.name == "baseline"]
    study._shared(study.Stages(tmp_path), tmp_path, plain, sizes, plain)
    assert [n for n, _ in ran] == ["data"]
    ran.clear()
    study._shared(study.Stages(tmp_path), tmp_path, plain, sizes, list(cells))
    assert [n for n, _ in ran] == ["data", "data-appearance"]  # no encoder: no cell run here needs one
    (cmd,) = ran[1][1]
    assert cmd[0] == "collect" and cmd[cmd.index("--randomize") + 1] == "appearance"
    assert cmd[cmd.index("--out") + 1] == str(tmp_path / "data" / "demos-appearance")
    ran.clear()
    study._shared(study.Stages(tmp_path), tmp_path, list(cells), sizes, list(cells))
    assert [n for n, _ in ran] == ["data", "data-appearance", "encoder-appearance"]
    (cmd,) = ran[2][1]
    assert cmd[:3] == ["pretrain-encoder", "--out", str(tmp_path / "encoders" / "appearance")]
    assert cmd[cmd.index("--randomize") + 1] == "appearance"
    assert cmd[cmd.index("--scenes") + 1] == str(sizes.scenes)


def test_report_only_keeps_a_retired_cell_and_reads_the_breadth_controls(tmp_path, capsys):
    """An exported study holding a cell the grid no longer has (the former `baseline@randomized`) still reports:
    the old row under "Other cells"; the data-breadth controls that ran are read out with what each asks."""
    rows = {"baseline": [1, 0, 1, 0], "baseline@breadth": [1, 1, 1, 0], "baseline@randomized": [0, 0, 1, 0]}
    for name, wins in rows.items():
        d = tmp_path / "cells" / f"{name}_s0"
        d.mkdir(parents=True)
        recs = [{"key": f"{g}/{i}", "group": g, "level": int(g != "id"), "episode": i, "task": "push",
                 "success": bool(w), "steps": 20} for g in ("id", "camera") for i, w in enumerate(wins)]
        (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert main(["study", "--grid", "paper", "--out", str(tmp_path), "--seeds", "0", "--report-only"]) == 0
    assert "cells not in the grid" in capsys.readouterr().out
    md = (tmp_path / "study.md").read_text()
    other = md.split("## Other cells", 1)[1].split("##", 1)[0]
    assert "| baseline@randomized |" in other
    assert "| baseline@breadth |" in md.split("## Data breadth", 1)[1].split("##", 1)[0]
    assert "- `baseline@breadth` vs `baseline`: do the randomized frames alone" in md
    data = json.loads((tmp_path / "study.json").read_text())
    assert ("baseline@breadth", "baseline", "control") in {(o["a"], o["b"], o["kind"]) for o in data["orderings"]}


def test_a_study_directory_resumes_whichever_grid_made_its_data(tmp_path, monkeypatch):
    """A `data` stage made with the randomized demonstrations (the `paper` grid before the breadth cells left it)
    is done for the `paper` grid now; one made without them gets them in a stage of their own when the `breadth`
    grid asks; a fresh directory collects them beside the corpus."""
    from worldpilot.experiments import study

    ran = []
    real_done = study.Stages.done
    monkeypatch.setattr(study.Stages, "run", lambda self, name, settings, commands: ran.append(name)
                        if not real_done(self, name, settings) else None)
    paper, sizes = study.GRIDS["paper-v1"].cells, study.GRIDS["paper-v1"].sizes
    breadth = list(study.GRIDS["breadth-v1"].cells)
    plain = [c for c in breadth if c.name == "baseline"]
    settings = {"demos": sizes.demos, "corpus": sizes.corpus, "kick": sizes.kick}
    old = study.Stages(tmp_path / "old")
    old.mark("data", {**settings, "randomized": True}, 1.0)
    study._shared(old, tmp_path / "old", plain, sizes, list(paper))  # no error: the stage is done
    assert ran == []
    made_by_paper = study.Stages(tmp_path / "new")
    made_by_paper.mark("data", {**settings, "randomized": False}, 1.0)
    study._shared(made_by_paper, tmp_path / "new", plain, sizes, breadth)
    assert ran == ["data-randomized", "data-appearance"]
    ran.clear()
    study._shared(study.Stages(tmp_path / "fresh"), tmp_path / "fresh", plain, sizes, breadth)
    assert ran == ["data", "data-appearance"]


def test_the_paper_grid_steers_by_the_shipped_wam_and_its_null_control(tmp_path, monkeypatch):
    """`paper` (second edition): `full` on the shipped feature WAM's cache, `full@null-wam` on the cache of the null control the
    study makes from it (`wam-control --control null`; no WAM is trained), `full@joint-dropout` with one dropout draw."""
    import argparse

    from worldpilot.experiments import study
    from worldpilot.experiments.demo import PRETRAINED_WAMS
    from worldpilot.train.trainer import add_arguments, run_from_args

    cells, sizes = study.GRIDS["paper"].cells, study.GRIDS["paper"].sizes
    by_name = {c.name: c for c in cells}
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    job = lambda name: run_from_args(parser.parse_args(  # noqa: E731
        study._cell_commands(tmp_path, by_name[name], 0, sizes, True)[0][1:]))
    full, null, joint = job("full"), job("full@null-wam"), job("full@joint-dropout")
    assert full.wam == str(PRETRAINED_WAMS["tabletop"]) and full.priors == str(tmp_path / "priors" / "feature")
    assert null.wam == str(tmp_path / "wam" / "null-feature") and null.preset == "full"
    # full takes the preset's dropout mode (None: SteeringConfig's, independent), the cell its own
    assert (joint.model.dropout_mode, full.model.dropout_mode) == ("joint", None) and joint.priors == full.priors
    assert full.optim.steps == 3500 and sizes.eval_episodes == 10  # the demo's recipe, half its episodes
    ran = []
    monkeypatch.setattr(study.Stages, "run", lambda self, name, settings, commands: ran.append((name, commands)))
    study._shared(study.Stages(tmp_path), tmp_path, list(cells), sizes, list(cells))
    made = [c for name, lanes in ran if name.startswith("wams") for lane in lanes for c in lane]
    assert made == [["wam-control", "--control", "null", "--from-wam", str(PRETRAINED_WAMS["tabletop"]), "--out",
                     str(tmp_path / "wam" / "null-feature")]]  # nothing trained: the shipped WAM and its control
    caches = [c for name, lanes in ran if name.startswith("priors") for lane in lanes for c in lane]
    assert sorted(c[c.index("--wam") + 1] for c in caches if c[0] == "precompute") == sorted(
        [str(PRETRAINED_WAMS["tabletop"]), str(tmp_path / "wam" / "null-feature")])
    # the oracle's training cache is the feature cache with the recorded future actions; its eval gets the expert's
    ((oracle,),) = [cmds for name, cmds in ran if name == "priors-oracle"]
    assert oracle[:3] == ["wam-control", "--control", "oracle"]
    assert oracle[oracle.index("--priors") + 1] == str(tmp_path / "priors" / "feature")
    train, ev = study._cell_commands(tmp_path, by_name["full@oracle-prior"], 0, sizes, True)
    assert train[train.index("--priors") + 1] == str(tmp_path / "priors" / "oracle") and "--oracle-prior" in ev
    # the shuffled control is derived from the same cache; its policy is evaluated with the real WAM online
    ((shuffled,),) = [cmds for name, cmds in ran if name == "priors-shuffled"]
    assert shuffled[:3] == ["wam-control", "--control", "shuffled"]
    train, ev = study._cell_commands(tmp_path, by_name["full@shuffled-prior"], 0, sizes, True)
    assert train[train.index("--priors") + 1] == str(tmp_path / "priors" / "shuffled")
    assert ev[ev.index("--wam") + 1] == str(PRETRAINED_WAMS["tabletop"]) and "--oracle-prior" not in ev
    # the recipe's view swaps reach every steered cell, and only those; `full@no-view-swap` takes them out
    assert full.view_swap == job("full@null-wam").view_swap == job("full@shuffled-prior").view_swap == 0.25
    assert job("baseline").view_swap == 0.0 and job("full@no-view-swap").view_swap == 0.0


def test_the_metaworld_grid_collects_trains_and_evaluates_on_metaworld(tmp_path, monkeypatch):
    """`metaworld` (issue 29): Metaworld's demonstrations and corpus, the VAE WAM trained on them and then its
    null-information control (after it: it is made from it), the shipped Metaworld encoder, `eval --suite metaworld`
    at the demo's episode cap, the Metaworld demo's recipe, three seeds."""
    from worldpilot.experiments import study
    from worldpilot.experiments.recipe import METAWORLD_EVAL_MAX_STEPS, PRETRAINED_ENCODERS

    grid = study.GRIDS["metaworld"]
    assert grid.suite == "metaworld" and grid.seeds == (0, 1, 2)
    assert [c.name for c in grid.cells] == ["baseline", "latent", "action", "full", "full@null-wam", "full@view-swap",
                                            "full@null-wam+view-swap"]
    assert [grid.seeds_of(c) for c in grid.cells[-2:]] == [(0,), (0,)]  # the view-swap rows: seed 0 only
    ran = []
    monkeypatch.setattr(study.Stages, "run", lambda self, name, settings, commands: ran.append((name, settings, commands)))
    study._shared(study.Stages(tmp_path), tmp_path, list(grid.cells), grid.sizes, list(grid.cells), grid.suite)
    names = [n for n, _, _ in ran]
    assert names[0] == "data" and ran[0][1]["suite"] == "metaworld"
    demos, corpus = ran[0][2][0][0], ran[0][2][1][0]
    assert demos[:6] == ["collect", "--suite", "metaworld", "--workers", "2", "--episodes"] and "350" in demos
    assert corpus[:3] == ["collect", "--suite", "metaworld"] and "--randomize" in corpus
    wams, made = (next(c for n, _, c in ran if n.startswith(k)) for k in ("wams-", "made-wams-"))
    assert names.index(next(n for n in names if n.startswith("wams-"))) < names.index(
        next(n for n in names if n.startswith("made-wams-")))  # the control is made from the trained WAM
    (train_wam,) = [c for lane in wams for c in lane]
    assert train_wam[:3] == ["train-wam", "--data", str(tmp_path / "data/demos")] and "--pretrain-data" in train_wam
    assert [c for lane in made for c in lane] == [["wam-control", "--control", "null", "--from-wam", str(tmp_path / "wam/mw"),
                                                   "--out", str(tmp_path / "wam/mw-null")]]
    caches = [c for n, _, lanes in ran if n.startswith("priors-") for lane in lanes for c in lane]
    assert sorted(c[c.index("--wam") + 1] for c in caches) == [str(tmp_path / "wam/mw"), str(tmp_path / "wam/mw-null")]
    by_name = {c.name: c for c in grid.cells}
    train, ev = study._cell_commands(tmp_path, by_name["full@null-wam"], 1, grid.sizes, True, suite=grid.suite)
    assert train[train.index("--encoder") + 1] == str(PRETRAINED_ENCODERS["metaworld"])
    assert train[train.index("--priors") + 1] == str(tmp_path / "priors/mw-null") and "2500" in train
    assert ev[ev.index("--suite") + 1] == "metaworld" and ev[ev.index("--max-steps") + 1] == str(METAWORLD_EVAL_MAX_STEPS)
    assert ev[ev.index("--seeds") + 1] == "1" and ev[ev.index("--episodes") + 1] == "6"
    assert "--view-swap" not in train  # Metaworld's recipe trains without view swaps; only its view-swap rows add them
    vs_train, _ = study._cell_commands(tmp_path, by_name["full@null-wam+view-swap"], 0, grid.sizes, True,
                                       suite=grid.suite)
    assert vs_train[vs_train.index("--view-swap") + 1] == "0.25"
    assert vs_train[vs_train.index("--priors") + 1] == str(tmp_path / "priors/mw-null")
    # the tabletop grids' commands did not change: no --suite, the tabletop encoder
    tt_train, tt_ev = study._cell_commands(tmp_path, study.GRIDS["paper"].cells[3], 0, study.GRIDS["paper"].sizes, True)
    assert "--suite" not in tt_ev and "--max-steps" not in tt_ev
    assert tt_train[tt_train.index("--encoder") + 1] == str(PRETRAINED_ENCODERS["tabletop"])


def test_each_seed_meets_its_own_scenes_in_the_second_edition(tmp_path):
    """`paper`: a cell of seed 1 is evaluated with `--seeds 1`, and the plans of two base seeds share no scene;
    the first edition's grids keep seed 0's scenes for every seed (their committed results were made so)."""
    from worldpilot.eval.rollout import plan_episodes
    from worldpilot.experiments import study

    def eval_seeds(grid, seed):
        g = study.GRIDS[grid]
        full = next(c for c in g.cells if c.name == "full")
        ev = study._cell_commands(tmp_path, full, seed, g.sizes, True, g.scenes_per_seed)[-1]
        return ev[ev.index("--seeds") + 1]

    assert [eval_seeds("paper", s) for s in (0, 1, 2)] == ["0", "1", "2"]
    assert [eval_seeds("paper-v1", s) for s in (0, 1)] == ["0", "0"]
    tasks = ["push", "stack"]
    scenes = [{(e.group, e.level, e.seed) for e in plan_episodes(tasks, ["id", "camera"], [1, 2], 10, [s])}
              for s in (0, 1)]
    assert len(scenes[0]) == 40 and not scenes[0] & scenes[1]
    # the controls run at all three seeds, the other rows at two
    g = study.GRIDS["paper"]
    by_name = {c.name: c for c in g.cells}
    for name in ("baseline", "latent", "action", "full", "full@null-wam", "full@shuffled-prior"):
        assert g.seeds_of(by_name[name]) == (0, 1, 2), name
    assert g.seeds_of(by_name["flow-init"]) == (0, 1) and g.seeds_of(by_name["flow-init"], (5,)) == (5,)


def test_the_orderings_carry_a_holm_adjusted_verdict(tmp_path):
    """Three orderings that ran: the raw interval of each, and the verdict after Holm's correction, which can only
    be as strong as the raw one (a claim at raw p 0.03 among three is within noise after it)."""
    import random

    rnd = random.Random(0)
    rates = {"baseline": 0.5, "latent": 0.62, "action": 0.5, "full": 0.9}
    for name, rate in rates.items():
        d = tmp_path / "cells" / f"{name}_s0"
        d.mkdir(parents=True)
        recs = [{"key": f"camera/1/{i}/0", "group": "camera", "level": 1, "episode": i, "task": "push",
                 "success": rnd.random() < rate, "steps": 20} for i in range(150)]
        (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert main(["study", "--grid", "paper", "--out", str(tmp_path), "--seeds", "0", "--report-only"]) == 0
    data = json.loads((tmp_path / "study.json").read_text())
    paper = [o for o in data["orderings"] if o["kind"] == "paper"]
    assert {(o["a"], o["b"]) for o in paper} >= {("full", "baseline"), ("latent", "baseline"), ("action", "baseline")}
    strength = {"reproduces": 2, "refuted": 2, "within noise": 1, "not run": 0}
    for o in paper:
        assert o["family"] == len(paper) and o["p_holm"] >= o["p"]
        assert strength[o["verdict"]] <= strength[o["raw_verdict"]]
    full = next(o for o in paper if (o["a"], o["b"]) == ("full", "baseline"))
    assert full["verdict"] == "reproduces"  # 0.9 against 0.5 survives any correction
    md = (tmp_path / "study.md").read_text()
    assert "| p (Holm) | verdict |" in md and "Holm's correction" in md


def test_a_cell_still_evaluating_is_left_out_of_the_report(tmp_path):
    """A study directory's cell whose eval/results.json is not written yet (its evaluation running, part of its
    episodes in eval/episodes.jsonl) is not reported on that part."""
    recs = [{"key": f"id/0/{i}/0", "group": "id", "level": 0, "episode": i, "task": "push", "success": True,
             "steps": 20} for i in range(4)]
    for name, finished in (("baseline", True), ("full", False)):
        d = tmp_path / "cells" / f"{name}_s0" / "eval"
        d.mkdir(parents=True)
        (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
        if finished:
            (d / "results.json").write_text("{}")
    assert main(["study", "--grid", "paper", "--out", str(tmp_path), "--seeds", "0", "--report-only"]) == 0
    data = json.loads((tmp_path / "study.json").read_text())
    assert sorted(data["cells"]) == ["baseline"]


def test_the_report_reads_table_1_axis_by_axis_beside_the_papers(tmp_path):
    """`full` beats `baseline` on the camera axis only (every camera scene it solves, baseline fails): the per-axis
    table gives +100 there and 0 elsewhere, each paired on the same scenes, with the paper's row beside it."""
    groups = ("id", "camera", "robot")
    for name in ("baseline", "full"):
        d = tmp_path / "cells" / f"{name}_s0"
        d.mkdir(parents=True)
        recs = [{"key": f"{g}/1/{i}/0", "group": g, "level": 1, "episode": i, "task": "push", "steps": 20,
                 "success": (g == "camera" and name == "full") or (g != "camera" and i % 2 == 0)}
                for g in groups for i in range(20)]
        (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert main(["study", "--grid", "paper", "--out", str(tmp_path), "--seeds", "0", "--report-only"]) == 0
    data = json.loads((tmp_path / "study.json").read_text())
    (row,) = [r for r in data["per_axis"] if (r["a"], r["b"]) == ("full", "baseline")]
    assert row["groups"]["camera"]["diff"] == 1.0 and row["groups"]["camera"]["ci95"][0] == 1.0
    assert row["groups"]["robot"]["diff"] == 0.0 and row["groups"]["id"]["diff"] == 0.0
    assert row["groups"]["total"]["diff"] == 0.5 and row["paper"]["camera"] == 22.4
    md = (tmp_path / "study.md").read_text()
    assert "## Axis by axis (Table 1's columns)" in md
    assert "| full − baseline | +0.0 [+0.0, +0.0] | +100.0 [+100.0, +100.0] | +0.0 [+0.0, +0.0] | +50.0" in md
    assert "| *paper* | *-0.1* | *+22.4* | *-7.3* |" in md


def test_a_cell_begun_under_another_recipe_is_not_resumed_as_this_one(tmp_path, monkeypatch):
    """A cell directory records the commands it was started with; when the grid's recipe has changed since (e.g.
    the steered cells' view swaps), the study refuses it, naming the cell, instead of evaluating its stale
    checkpoint."""
    import pytest

    from worldpilot.errors import UserError
    from worldpilot.experiments import study

    grid = study.GRIDS["smoke"]
    cell = grid.cells[1]
    d = tmp_path / "cells" / f"{cell.name}_s0"
    d.mkdir(parents=True)
    (d / "commands.json").write_text(json.dumps([["train", "--preset", "full", "--view-swap", "0"]]))
    monkeypatch.setattr(study.subprocess, "Popen", lambda *a, **k: pytest.fail("a stale cell was run"))
    with pytest.raises(UserError, match=f"{cell.name}_s0"):
        study._run_cells(tmp_path, [(cell, 0)], grid.sizes, 1, True)
    assert "started with other commands" in (d / "cell.log").read_text()
    (d / "commands.json").unlink()  # a fresh cell records its commands before it runs anything
    ran = []
    monkeypatch.setattr(study.subprocess, "Popen", lambda cmd, **k: ran.append(cmd) or type("P", (), {"wait": lambda s: 0})())
    study._run_cells(tmp_path, [(cell, 0)], grid.sizes, 1, True)
    assert json.loads((d / "commands.json").read_text())[0][0] == "train" and len(ran) == 2


def test_heartbeat_keeps_a_running_invocations_wall_time(tmp_path):
    """A study killed between two cells keeps its history entry up to the last beat (and its copy in --results)."""
    import time

    from worldpilot.experiments.study_export import heartbeat

    out, results = tmp_path / "study", tmp_path / "results"
    out.mkdir()
    t0, ran = time.time() - 5.0, []
    stop = heartbeat(out, results, t0, lambda: len(ran), 4, every=0.05)
    time.sleep(0.3)
    ran.append("a_s0")
    time.sleep(0.3)
    stop.set()
    time.sleep(0.1)
    runs = json.loads((out / "history.json").read_text())
    assert len(runs) == 1 and runs[0]["cells_run"] == 1 and runs[0]["cells"] == 4
    # the beats' wall time, not the start's (5.0): beats every 0.05 s over 0.6 s, of which a loaded machine may
    # delay the last ones (5.4 seen with two other jobs on both cores), so only a beat's having run is asserted
    assert 5.1 <= runs[0]["seconds"] < 30
    assert json.loads((results / "history.json").read_text()) == runs
    before = (out / "history.json").read_text()
    time.sleep(0.2)
    assert (out / "history.json").read_text() == before  # stopped: no more beats
