"""bench/at_steps.py: runs side by side at equal env steps, from run dirs or a results file."""

import json

import pytest

from bench import at_steps


def write_run(path, records):
    path.mkdir(parents=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def test_cells_are_the_last_record_at_or_before_each_mark(tmp_path, capsys):
    a = write_run(tmp_path / "a", [
        {"env_steps": 100, "train_return": 5.0, "alpha": 0.5},
        {"env_steps": 200, "train_return": 1234.4, "alpha": 0.25, "eval_return": 7.0},
        {"env_steps": 300, "train_return": 1500.0, "alpha": 0.125},
    ])  # fmt: skip
    b = write_run(tmp_path / "b", [{"env_steps": 200, "train_return": -3.0, "alpha": None}])
    assert at_steps.main([str(a), str(b), "--every", "150"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| env steps (train_return / eval_return / alpha) | a | b |"
    # 150: a's record at 100; b has none that early. 300: b never got there.
    assert lines[2] == "| 0.00M | 5.0 / - / 0.500 | - |"
    assert lines[3] == "| 0.00M | 1,500 / - / 0.125 | - |"
    assert at_steps.main([str(a), str(b), "--steps", "200", "--keys", "eval_return", "alpha"]) == 0
    assert capsys.readouterr().out.splitlines()[2] == "| 0.00M | 7.0 / 0.250 | - / - |"


def test_members_of_one_run_and_runs_of_one_name_get_columns_of_their_own(tmp_path, capsys):
    recs = [{"env_steps": 10, "seed": s, "variant": {"tau": t}, "train_return": float(s)}
            for s in (0, 1) for t in (0.1,)]  # fmt: skip
    one = write_run(tmp_path / "m" / "run", recs)
    two = write_run(tmp_path / "x" / "run", [{"env_steps": 10, "train_return": 9.0}])
    three = write_run(tmp_path / "y" / "run", [{"env_steps": 10, "train_return": 8.0}])
    argv = [str(one), str(two), str(three), "--steps", "10", "--keys", "train_return"]
    assert at_steps.main(argv) == 0
    head, _, row = capsys.readouterr().out.splitlines()
    names = [c.strip() for c in head.split("|")[2:-1]]
    assert names == ["run[tau=0.1 seed=0]", "run[tau=0.1 seed=1]", "run", "y/run"]
    assert row == "| 0.00M | 0.000 | 1.0 | 9.0 | 8.0 |"


def test_bad_input_is_one_line_and_status_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        at_steps.main([str(tmp_path / "none")])
    assert e.value.code == 2 and "no metrics.jsonl" in capsys.readouterr().err
    run = write_run(tmp_path / "r", [{"env_steps": 10}])
    with pytest.raises(SystemExit) as e:
        at_steps.main([str(run), "--every", "0"])
    assert e.value.code == 2
    assert at_steps.main([str(run), "--every", "100"]) == 1  # no mark reached


def test_a_results_file_gives_a_column_per_run(tmp_path, capsys):
    # bench/results' layout: {"runs": {name: {"config": ..., "records": [...]}}}
    runs = {
        "goal_seed0": {"config": {}, "records": [{"env_steps": 10, "train_return": 3.0}]},
        "goal_seed1": {"config": {}, "records": [{"env_steps": 10, "train_return": 4.0}]},
    }
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"card": "x", "runs": runs}))
    lever = write_run(tmp_path / "lever", [{"env_steps": 10, "train_return": 5.0}])
    argv = [str(results), str(lever), "--steps", "10", "--keys", "train_return"]
    assert at_steps.main(argv) == 0
    head, _, row = capsys.readouterr().out.splitlines()
    assert [c.strip() for c in head.split("|")[2:-1]] == ["goal_seed0", "goal_seed1", "lever"]
    assert row == "| 0.00M | 3.0 | 4.0 | 5.0 |"
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"curves": {}}))
    with pytest.raises(SystemExit) as e:
        at_steps.main([str(other)])
    assert e.value.code == 2 and "not a results file" in capsys.readouterr().err
