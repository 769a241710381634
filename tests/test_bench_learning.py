"""bench/learning.py: merging earlier calls' curves (what it takes and refuses); PPO settings."""

import json
import sys

import pytest

from bench import learning as L


def write(path, env="ant", curves=None):
    pts = [{"wall_s": 30.0, "env_steps": 1, "eval_return": None},
           {"wall_s": 90, "env_steps": 2, "eval_return": 0.0}]  # fmt: skip
    path.write_text(json.dumps({"args": {"env": env}, "curves": curves or {"brax_ppo": pts}}))
    return path


def test_merge_loads_a_learning_json_and_a_zero_return_counts(tmp_path):
    curves = L.load_curves(write(tmp_path / "a.json"), "ant")
    assert list(curves) == ["brax_ppo"] and len(curves["brax_ppo"]) == 2
    assert L.return_by(curves["brax_ppo"], 2) == 0.0  # 0.0 is a return, None is not
    assert L.return_by(curves["brax_ppo"], 1) is None
    # its last point is at 90 s: a 2-minute mark is past its end, 1.5 minutes is not
    assert L.ended_before(curves["brax_ppo"], 2) and not L.ended_before(curves["brax_ppo"], 1.5)


@pytest.mark.parametrize(
    "content, message",
    [
        ("{", "not a learning.json"),
        (json.dumps({"curves": {}}), "not a learning.json"),
        (json.dumps({"args": {"env": "humanoid"}, "curves": {}}), "on 'humanoid'"),
        (json.dumps({"args": {"env": "ant"}, "curves": {"x": [{"wall_s": "1"}]}}), "curve 'x'"),
        (json.dumps({"args": {"env": "ant"}, "curves": {"x": {"wall_s": 1}}}), "curve 'x'"),
    ],
)
def test_merge_refuses_what_is_not_a_curve_of_this_env(tmp_path, content, message):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(ValueError, match=message):
        L.load_curves(f, "ant")


def test_merge_refuses_a_trainer_given_twice(tmp_path, monkeypatch, capsys):
    a, b = write(tmp_path / "a.json"), write(tmp_path / "b.json")
    argv = ["bench.learning", "--env", "ant", "--merge", str(a), str(b), "--trainers",
            "--out-dir", str(tmp_path / "out")]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as e:
        L.main()
    assert e.value.code == 2
    assert f"--merge {b}: brax_ppo given twice" in capsys.readouterr().err


def test_ppo_settings_by_task():
    """Brax's colab settings per task; --ppo-envs replaces the envs count and the batch keeps at
    most 8 transitions per env (Brax needs batch x minibatches to divide into whole envs)."""
    ant, hum = L.ppo_settings("ant", None), L.ppo_settings("humanoid", None)
    assert (ant["num_envs"], ant["batch_size"], ant["reward_scaling"]) == (4096, 2048, 10)
    assert (hum["num_envs"], hum["batch_size"], hum["unroll_length"]) == (2048, 1024, 10)
    assert hum["reward_scaling"] == 0.1 and hum["num_updates_per_batch"] == 8
    assert L.ppo_settings("inverted_pendulum", None) == ant  # a task the colab does not list
    small = L.ppo_settings("ant", 16)
    assert (small["num_envs"], small["batch_size"]) == (16, 128)
    assert small["batch_size"] * 32 % small["num_envs"] == 0
    assert L.PPO_SETTINGS["ant"]["num_envs"] == 4096  # the table itself is left as it was


def test_tables_by_mark_take_the_best_and_the_minute_before(tmp_path, monkeypatch, capsys):
    pts = [{"wall_s": w, "env_steps": 0, "eval_return": r}
           for w, r in ((50, 100.0), (130, 900.0), (170, 300.0), (230, None))]  # fmt: skip
    assert L.return_by(pts, 3) == 900.0 and L.mean_before(pts, 3) == 600.0
    assert L.mean_before(pts, 4) is None and L.mean_before(pts, 1) == 100.0
    f = tmp_path / "a.json"
    f.write_text(json.dumps({"args": {"env": "ant"}, "curves": {"ours": pts}}))
    argv = ["bench.learning", "--env", "ant", "--merge", str(f), "--trainers", "--marks", "1",
            "3", "5", "--out-dir", str(tmp_path / "out")]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert L.main() == 0
    out = capsys.readouterr().out.splitlines()
    best, mean = (
        out.index("ant: best eval return reached by each wall-clock mark (minutes)"),
        out.index("ant: mean eval return over the minute before each wall-clock mark (minutes)"),
    )
    assert out[best + 2].split() == ["ours", "100", "900", "900*"]
    assert out[mean + 2].split() == ["ours", "100", "600", "-"]
    no_trainers = [a for a in argv if a != "--trainers"]  # --merge alone trains nothing
    monkeypatch.setattr(sys, "argv", [*no_trainers[:-2], "--out-dir", str(tmp_path / "m")])
    assert L.main() == 0 and not (tmp_path / "m" / "ours").exists()
    assert json.loads((tmp_path / "m" / "learning.json").read_text())["curves"].keys() == {"ours"}
    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", [*argv[:-4], "0", "--out-dir", str(tmp_path / "o")])
    with pytest.raises(SystemExit) as e:
        L.main()
    assert e.value.code == 2 and "--marks: minutes above 0" in capsys.readouterr().err


def test_a_settings_seeds_share_one_colour_and_one_legend_entry(tmp_path):
    from bench import learning

    names = ["FP-DRL, H200, seed 0", "FP-DRL, H200, seed 12 (to 6 min)", "Brax PPO", "SAC, seed 1"]
    assert learning.seed_groups(names) == {
        "FP-DRL, H200, seed 0": "FP-DRL, H200",
        "FP-DRL, H200, seed 12 (to 6 min)": "FP-DRL, H200",
        "Brax PPO": "Brax PPO",
        "SAC, seed 1": "SAC",
    }
    curves = {n: [{"wall_s": 60.0 * i, "eval_return": float(i)} for i in range(3)] for n in names}
    legend = learning.plot(curves, tmp_path / "p.png", "ant")
    assert legend == ["FP-DRL, H200 (2 runs)", "Brax PPO", "SAC"]
    assert (tmp_path / "p.png").stat().st_size > 0
