"""`worldpilot compare`: two evaluations side by side on the same scenes, refused on other scenes."""

import json

import pytest

from worldpilot.cli import main
from worldpilot.eval.compare import CompareError, compare
from worldpilot.eval.report import paired_difference, wilson


def write_eval(d, wins, suite="tabletop", task="push", seed_of=lambda i: 1000 + i):
    """An `eval --out` directory: episodes.jsonl (one per (group, episode)) and eval_config.json."""
    d.mkdir(parents=True)
    recs = [{"key": f"{g}/{int(g != 'id')}/{i}/0", "group": g, "level": int(g != "id"), "episode": i,
             "task": task, "seed": seed_of(i), "success": bool(w)} for g, ws in wins.items() for i, w in enumerate(ws)]
    (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    (d / "eval_config.json").write_text(json.dumps({"suite": suite, "plan": {"episodes": 1}}))
    return recs


def test_compare_prints_both_rates_and_the_paired_difference(tmp_path, capsys):
    a = write_eval(tmp_path / "a", {"id": [1, 1, 1, 0], "camera": [1, 1, 0, 0, 1, 1]})
    b = write_eval(tmp_path / "b", {"id": [1, 0, 1, 0], "camera": [0, 1, 0, 0, 0, 1]})
    res = compare(tmp_path / "a", tmp_path / "b")
    assert res["episodes"] == 10 and res["a"]["total"]["successes"] == 4 and res["b"]["total"]["successes"] == 2
    assert res["a"]["id"]["ci95"] == [round(x, 6) for x in wilson(3, 4)]
    assert res["diff"]["total"] == paired_difference(a, b)["total"]  # the demo's own paired bootstrap
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--names", "full,baseline",
                 "--json", str(tmp_path / "d.json")]) == 0
    out = capsys.readouterr().out
    assert "| full − baseline |" in out and "| Camera |" in out and "10 paired episodes" in out
    assert json.loads((tmp_path / "d.json").read_text())["diff"]["total"]["diff"] == pytest.approx(2 / 6, abs=1e-6)


def test_compare_refuses_other_scenes(tmp_path, capsys):
    write_eval(tmp_path / "a", {"id": [1, 0, 1]})
    write_eval(tmp_path / "other-task", {"id": [1, 0, 1]}, task="stack")
    write_eval(tmp_path / "other-seed", {"id": [1, 0, 1]}, seed_of=lambda i: 7 + i)
    write_eval(tmp_path / "metaworld", {"id": [1, 0, 1]}, suite="metaworld")
    write_eval(tmp_path / "longer", {"id": [1, 0, 1, 1, 1]})
    with pytest.raises(CompareError, match="task 'push' in .* and 'stack'"):
        compare(tmp_path / "a", tmp_path / "other-task")
    with pytest.raises(CompareError, match="has seed 1000 in"):
        compare(tmp_path / "a", tmp_path / "other-seed")
    with pytest.raises(CompareError, match="suite 'tabletop'.*'metaworld'"):
        compare(tmp_path / "a", tmp_path / "metaworld")
    with pytest.raises(CompareError, match="3 episodes, .* 5, 3 shared; pass --shared-only"):
        compare(tmp_path / "a", tmp_path / "longer")
    assert compare(tmp_path / "a", tmp_path / "longer", shared_only=True)["episodes"] == 3
    # on the command line: one line naming the problem, exit 2
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "nowhere")]) == 2
    assert "episodes.jsonl not found" in capsys.readouterr().err
