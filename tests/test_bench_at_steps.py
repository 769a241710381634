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


def test_two_results_files_with_one_run_name_keep_both_runs(tmp_path, capsys):
    for stem, value in (("day1", 3.0), ("day2", 4.0), ("day3", 5.0)):
        runs = {"seed0": {"config": {}, "records": [{"env_steps": 10, "train_return": value}]}}
        (tmp_path / f"{stem}.json").write_text(json.dumps({"runs": runs}))
    argv = [str(tmp_path / f"day{i}.json") for i in (1, 2, 3)] + ["--steps", "10"]
    assert at_steps.main(argv + ["--keys", "train_return"]) == 0
    head, _, row = capsys.readouterr().out.splitlines()
    assert [c.strip() for c in head.split("|")[2:-1]] == ["seed0", "day2/seed0", "day3/seed0"]
    assert row == "| 0.00M | 3.0 | 4.0 | 5.0 |"


def test_windows_give_each_runs_mean_and_each_groups_spread_and_ratio(tmp_path, capsys):
    def run(name, evals, last_step):
        recs = [{"env_steps": s, "eval_return": e} for s, e in evals]
        return write_run(tmp_path / name, recs + [{"env_steps": last_step, "train_return": 1.0}])

    # window 2M:4M holds the records at 2.5M and 3.5M (LO <= steps < HI), not the one at 4M
    a = run("base_s0", [(2_500_000, 100.0), (3_500_000, 300.0), (4_000_000, 9e9)], 6_000_000)
    b = run("base_s1", [(2_500_000, 400.0)], 6_000_000)
    c = run("new_s0", [(2_500_000, 450.0), (4_500_000, 600.0)], 5_000_000)  # stops before 6M
    argv = [
        str(a),
        str(b),
        str(c),
        "--windows",
        "2M:4M",
        "4e6:6e6",
        "--keys",
        "eval_return",
        "--group",
        "base=base_*",
        "--group",
        "new=new_*,nothing*",
        "--base",
        "base",
    ]
    assert at_steps.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| run | eval_return, 2-4M | eval_return, 4-6M |"
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in lines[2:]}
    assert rows["base_s0"] == ["200 (0.67x)", "9,000,000,000 (1.00x)"]
    assert rows["base_s1"] == ["400 (1.33x)", "-"]  # no eval in 4-6M
    assert rows["new_s0"] == ["450 (1.50x)", "-"]  # stopped at 5M, before the window's end
    # base: mean ± sample std of 200 and 400; the 4-6M cell from one of its two runs
    assert rows["base (2 runs)"] == ["300 ± 141", "9,000,000,000 ± 0.000 (n=1)"]
    assert rows["new (1 run)"] == ["450 (1.50x)", "-"]


def test_bad_windows_and_groups_are_refused_with_status_2(tmp_path, capsys):
    run = write_run(tmp_path / "r", [{"env_steps": 10}])
    for extra in (["--windows", "6M:2M"], ["--windows", "2M"], ["--windows", "x:2M"],
                  ["--group", "a=r"], ["--windows", "0:1M", "--group", "nolabel"],
                  ["--windows", "0:1M", "--group", "a=r", "--base", "b"],
                  ["--windows", "0:1M", "--group", "a=nothing*"]):  # fmt: skip
        with pytest.raises(SystemExit) as e:
            at_steps.main([str(run), *extra])
        assert e.value.code == 2, extra
    assert "LO:HI" in capsys.readouterr().err
