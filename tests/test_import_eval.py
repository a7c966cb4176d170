"""`worldpilot import-eval`: the release's LIBERO-Plus evaluation files (tests/fixtures/release_eval/, written from
their format) read into our tables: per category and Total as our `eval --suite libero-plus` reports them, per suite,
with the episodes keyed by instance id when the benchmark's clone is given (tests/plus_fixture.py), so that `compare`
pairs them with ours; otherwise totals only, shown beside ours unpaired. A malformed file is one line naming the file,
the field, what was expected and what was found."""

import json
import shutil
from pathlib import Path

import pytest

from tests.plus_fixture import REWRITE, make_clone
from worldpilot.cli import main
from worldpilot.eval import report
from worldpilot.eval.compare import CompareError, compare
from worldpilot.eval.import_eval import ImportEvalError, import_release

FIX = Path(__file__).resolve().parent / "fixtures" / "release_eval"
# the fixture run's outcomes per category (tests/fixtures/release_eval/README.md): (successes, instances)
EXPECTED = {"camera": (2, 2), "robot": (1, 2), "language": (1, 1), "light": (0, 1), "background": (1, 2),
            "noise": (1, 2), "layout": (1, 2)}


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    return make_clone(tmp_path_factory.mktemp("libero-plus"))


def _counts(res: dict) -> dict:
    return {a: (c["successes"], c["episodes"]) for a, c in res["groups"].items()}


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def test_a_complete_run_with_the_clone_becomes_our_per_instance_records(clone, tmp_path, capsys):
    out = tmp_path / "release"
    assert main(["import-eval", str(FIX / "complete"), "--libero-plus-root", str(clone), "--out", str(out), "--label",
                 "release"]) == 0
    printed = capsys.readouterr().out
    assert "| Model | Camera | Robot | Language | Light | Background | Noise | Layout | Total |" in printed
    assert "| release | 100.0 ±32.9 | 50.0 ±40.5 | 100.0 ±39.7 | 0.0 ±39.7 |" in printed and "12 / 12 |" in printed
    res = json.loads((out / "results.json").read_text())
    assert _counts(res) == EXPECTED and (res["total"]["successes"], res["total"]["episodes"]) == (7, 12)
    assert res["suite"] == "libero-plus" and res["seed"] == 7 and res["libero_plus"]["complete"]
    assert res["checkpoint"] == "/ckpt/0401_all/WorldPilot/checkpoints/steps_50000_pytorch_model.pt"
    assert res["groups"]["robot"]["levels"]["5"]["episodes"] == 1  # the clone's difficulty labels
    assert res["source"]["paired"] and res["source"]["suites"]["libero_object"]["from"] == "the logs' episodes"
    recs = _jsonl(out / "episodes.jsonl")
    assert [r["key"] for r in recs] == [f"plus/libero_object/{i}" for i in range(1, 13)]
    by = {r["episode"]: r for r in recs}
    assert by[7]["group"] == "language" and by[7]["instruction"] == REWRITE and by[7]["success"] is True
    assert by[3]["task"] == "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    assert by[3]["instruction"].endswith("view 30 15 100 0 0 initstate 0") and "seed" not in by[3]
    table = (out / "table.md").read_text()
    assert "# LIBERO-Plus instances: release" in table and "| libero_object | 100.0 ±32.9 |" in table
    assert "## Success by difficulty level" in table


def test_without_the_clone_only_the_totals_come_over_and_say_why(tmp_path, capsys):
    res = import_release([FIX / "complete"], tmp_path / "release")
    assert _counts(res) == EXPECTED and not res["source"]["paired"]
    assert "without --libero-plus-root" in res["source"]["reason"]
    assert not (tmp_path / "release" / "episodes.jsonl").exists()
    assert "## Success by difficulty level" not in (tmp_path / "release" / "table.md").read_text()


def test_a_resumed_run_is_rebuilt_from_its_logs_and_its_json_alone_is_refused(clone, tmp_path):
    whole = import_release([FIX / "complete"], tmp_path / "whole", clone)
    res = import_release([FIX / "resumed"], tmp_path / "resumed", clone)  # a crashed run, then --start-task-id 5
    assert res["groups"] == whole["groups"] and res["total"] == whole["total"]
    recs = _jsonl(tmp_path / "resumed" / "episodes.jsonl")
    assert [r["source"].split("/")[-2] for r in recs] == ["20260601_110000"] * 5 + ["20260601_120000"] * 7
    # the resumed run's files alone: its episodes, marked partial (its json's successes cover tasks 5.. only)
    tail = import_release([FIX / "resumed" / "20260601_120000"], tmp_path / "tail", clone)
    c = tail["libero_plus"]
    assert (c["run"], c["selected"], c["complete"]) == (7, 12, False) and tail["total"]["successes"] == 4
    assert "5 selected instances have no result" in (tmp_path / "tail" / "table.md").read_text()
    with pytest.raises(ImportEvalError, match=r"20260601_120000/libero_object.json: written by a run resumed at task "
                                              r"5 .*covers tasks 5.. only; give the earlier runs' logs too"):
        import_release([FIX / "resumed"], tmp_path / "x")  # without the clone: no categories to rebuild


def test_four_suites_of_totals_and_the_overall_file(tmp_path):
    res = import_release([FIX / "totals_only"], tmp_path / "release")
    assert res["total"]["episodes"] == 10030 and res["groups"]["camera"]["episodes"] == 1599
    overall = json.loads((FIX / "totals_only" / "overall_results.json").read_text())
    assert res["total"]["successes"] == overall["overall"]["success_count"]
    assert list(res["source"]["suites"]) == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert "category totals only" in res["source"]["reason"]
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(FIX / "totals_only" / "overall_results.json", alone)
    only = import_release([alone], tmp_path / "overall")  # aggregate_results.py's file alone: no per-suite split
    assert only["groups"] == res["groups"] and only["total"] == res["total"] and not only["source"]["suites"]
    bad = tmp_path / "bad"
    shutil.copytree(FIX / "totals_only", bad)
    overall["Sensor Noise"]["success_count"] += 1
    overall["overall"]["success_count"] += 1
    overall["Sensor Noise"]["success_rate"] = overall["Sensor Noise"]["success_count"] / 1601
    overall["overall"]["success_rate"] = overall["overall"]["success_count"] / 10030
    (bad / "overall_results.json").write_text(json.dumps(overall))
    with pytest.raises(ImportEvalError, match=r"overall_results.json: field 'Sensor Noise': expected the suites' sum, "
                                              r"success_count 1073 of total_count 1601, found .*1074"):
        import_release([bad], tmp_path / "x")


def _copy(tmp_path: Path, name: str = "complete") -> Path:
    d = tmp_path / name
    shutil.copytree(FIX / "complete", d)
    return d


def test_a_malformed_file_is_named_with_its_field_expected_and_found(tmp_path, capsys):
    out = str(tmp_path / "x")
    assert main(["import-eval", str(FIX / "malformed"), "--out", out]) == 2
    err = capsys.readouterr().err
    assert (f"{FIX / 'malformed' / 'libero_object.json'}: field 'Camera Viewpoints.success_count': expected an "
            "integer from 0 to its total_count (2), found '2'") in err
    assert main(["import-eval", str(FIX / "malformed_log"), "--out", out]) == 2
    err = capsys.readouterr().err
    assert (f"{FIX / 'malformed_log' / 'libero_object.log'}: field 'Arguments.start_task_id': expected an integer "
            ">= 0, found 'zero'") in err
    d = _copy(tmp_path, "a")
    data = json.loads((d / "libero_object.json").read_text())
    data["Camera Viewpoint"] = data.pop("Camera Viewpoints")
    (d / "libero_object.json").write_text(json.dumps(data))
    with pytest.raises(ImportEvalError, match=r"libero_object.json: field 'Camera Viewpoint': expected a category "
                                              r"name, one of \['Camera Viewpoints'.*found 'Camera Viewpoint'"):
        import_release([d], tmp_path / "x")
    d = _copy(tmp_path, "b")
    data = json.loads((d / "libero_object.json").read_text())
    data["Objects Layout"]["success_count"] = 2  # the log says 1
    (d / "libero_object.json").write_text(json.dumps(data))
    with pytest.raises(ImportEvalError, match=r"libero_object.json: field 'success_count \(all categories\)': "
                                              r"expected 7, the successes of its log libero_object.log, found 8"):
        import_release([d], tmp_path / "x")
    d = _copy(tmp_path, "c")
    log = (d / "libero_object.log").read_text()
    (d / "libero_object.log").write_text(log.replace("# episodes completed so far: 12", "# episodes completed so "
                                                                                       "far: 13"))
    with pytest.raises(ImportEvalError, match=r"libero_object.log: field '# episodes completed so far': expected 12 "
                                              r"\(its 'Success:' records\), found 13"):
        import_release([d], tmp_path / "x")
    (d / "libero_object.log").write_text(log.replace('"task_suite_name": "libero_object"',
                                                     '"task_suite_name": "libero_goal"'))
    with pytest.raises(ImportEvalError, match=r"field 'Arguments.task_suite_name': expected the file's suite, "
                                              r"'libero_object', found 'libero_goal'"):
        import_release([d], tmp_path / "x")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ImportEvalError, match=r"expected the release's evaluation files .*found none"):
        import_release([empty], tmp_path / "y")


def test_another_benchmark_version_is_not_paired_and_says_where(clone, tmp_path):
    d = _copy(tmp_path)
    log = (d / "libero_object.log").read_text()
    (d / "libero_object.log").write_text(log.replace("initstate 0 noise 41", "initstate 0 noise 42"))
    res = import_release([d], tmp_path / "release", clone)
    assert not res["source"]["paired"] and _counts(res) == EXPECTED  # the totals from the json, as the release says
    assert "task id 1 ran 'pick up the alphabet soup and place it in the basket view 0 0 100 0 0 initstate 0 noise " \
           "42', where the clone's instance 2" in res["source"]["reason"]
    data = json.loads((FIX / "complete" / "libero_object.json").read_text())
    data["Light Conditions"]["total_count"] = 297  # the released benchmark's, not the fixture clone's
    d = _copy(tmp_path, "other")
    (d / "libero_object.json").write_text(json.dumps(data))
    res = import_release([d], tmp_path / "release2", clone)
    assert not res["source"]["paired"] and "Light Conditions total_count 297, where the clone's libero_object has " \
                                           "1" in res["source"]["reason"]


def _ours(directory: Path, clone: Path, outcomes: dict[int, bool]) -> Path:
    """An `eval --suite libero-plus --out` directory of ours on the given instance ids (records as the runner writes
    them: key, group, level, task, instance, scene seed, success)."""
    from worldpilot.eval.rollout import episode_seed
    from worldpilot.sim.libero import plus

    insts = {i.id: i for i in plus.catalog(clone, check=lambda _i: [])}
    recs = [{"key": insts[i].key, "group": insts[i].axis, "level": insts[i].level, "episode": i, "base_seed": 0,
             "task": insts[i].task, "instance": insts[i].name, "suite": "libero_object",
             "seed": episode_seed(0, insts[i].axis, insts[i].level, i), "success": ok} for i, ok in outcomes.items()]
    directory.mkdir()
    (directory / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    (directory / "eval_config.json").write_text(json.dumps({"suite": "libero-plus"}))
    res = report.summarize(recs, groups=sorted({r["group"] for r in recs}), levels=[1, 2, 3, 4, 5],
                           tasks=sorted({r["task"] for r in recs}), suite="libero-plus", preset="full")
    (directory / "results.json").write_text(json.dumps(res))
    return directory


def test_compare_pairs_the_release_with_ours_by_instance_or_shows_totals_unpaired(clone, tmp_path, capsys):
    release = tmp_path / "release"
    import_release([FIX / "complete"], release, clone)
    ours = _ours(tmp_path / "ours", clone, {1: False, 3: True, 5: True})  # the release: 1 yes, 3 yes, 5 no
    with pytest.raises(CompareError, match="the plans differ: .* 3 episodes, .* 12, 3 shared; pass --shared-only"):
        compare(ours, release)
    res = compare(ours, release, shared_only=True)
    assert res["episodes"] == 3 and res["diff"]["noise"]["diff"] == -1.0 and res["diff"]["robot"]["diff"] == 1.0
    assert res["diff"]["total"]["diff"] == 0.0
    assert main(["compare", str(ours), str(release), "--shared-only", "--names", "ours,release"]) == 0
    assert "| ours − release |" in capsys.readouterr().out
    totals = tmp_path / "totals"
    import_release([FIX / "complete"], totals)  # no clone: totals only
    assert main(["compare", str(ours), str(totals), "--names", "ours,release", "--json", str(tmp_path / "c.json")]) == 0
    out = capsys.readouterr().out
    assert f"The two cannot be paired: {totals} holds category totals only (without --libero-plus-root" in out
    assert "| ours | 100.0 ±39.7 | 100.0 ±39.7 | — | — | — | 0.0 ±39.7 | — | 66.7 ±" in out
    assert "| release | 100.0 ±32.9 | 50.0 ±40.5 |" in out
    assert "−" not in out.split("Side by side")[1]  # no difference row
    assert json.loads((tmp_path / "c.json").read_text())["paired"] is False
    with pytest.raises(ImportEvalError, match="holds an evaluation of ours"):  # never over one of our evaluations
        import_release([FIX / "complete"], ours)
    assert len(_jsonl(ours / "episodes.jsonl")) == 3
