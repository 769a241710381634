"""fpdrl_mjx.report: the paper's best-eval-in-the-last-10% metric and its Markdown table."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from fpdrl_mjx import names, report

EARLY_HIGH = 1e4  # an eval far above the rest at 10% of training: must never count


def write_run(
    root: Path,
    name: str,
    *,
    env: str,
    actor: str,
    critic: str,
    seed: int,
    records: list[dict[str, Any]],
    total_steps: int = 1000,
    **settings: Any,
) -> Path:
    run = root / name
    run.mkdir()
    config = dict(env=env, actor=actor, critic=critic, seed=seed, total_steps=total_steps)
    config.update(settings)
    (run / "config.json").write_text(json.dumps(config))
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return run


def curve(at_900: float, at_1000: float) -> list[dict[str, Any]]:
    """Evals every 100 steps up to 1000, a high early eval, training-only records in between."""
    recs: list[dict[str, Any]] = []
    for step in range(100, 1001, 50):
        rec: dict[str, Any] = {"env_steps": step, "train_return": 0.0}
        if step % 100 == 0:
            rec["eval_return"] = {100: EARLY_HIGH, 900: at_900, 1000: at_1000}.get(step, 1.0)
        recs.append(rec)
    return recs


# (env, actor, critic) -> per seed (eval at 900, eval at 1000); the metric is their max.
TABLE = {
    ("ant", "flow", "quantile"): [(10, 12), (14, 11), (13, 16)],  # 12, 14, 16 -> 14 ± 2
    ("ant", "gaussian", "mean"): [(8, 9), (11, 7)],  # 9, 11 -> 10 ± 1.414
    ("hopper", "flow", "quantile"): [(3, 2), (5, 4), (1, 7)],  # 3, 5, 7 -> 5 ± 2
    ("hopper", "gaussian", "mean"): [(6, 6), (10, 9)],  # 6, 10 -> 8 ± 2.828
}

EXPECTED_TABLE = """\
| Task | FP-DRL | SAC |
| --- | --- | --- |
| ant | **14.0 ± 2.0** (n=3) | 10.0 ± 1.4 (n=2) |
| hopper | 5.0 ± 2.0 (n=3) | **8.0 ± 2.8** (n=2) |
"""


@pytest.fixture
def runs(tmp_path: Path) -> list[Path]:
    dirs = []
    for (env, actor, critic), seeds in TABLE.items():
        for seed, (a, b) in enumerate(seeds):
            dirs.append(
                write_run(
                    tmp_path,
                    f"{env}-{actor}-{critic}-{seed}",
                    env=env,
                    actor=actor,
                    critic=critic,
                    seed=seed,
                    records=curve(a, b),
                )
            )
    return dirs


def test_paper_metric_ignores_an_early_high_eval() -> None:
    assert report.paper_metric(curve(3.0, 2.0)) == 3.0  # EARLY_HIGH at step 100 does not count


def test_paper_metric_window_is_relative_to_the_largest_logged_step() -> None:
    recs = [
        {"env_steps": 850, "eval_return": 99.0},  # below 0.9 * 1000
        {"env_steps": 900, "eval_return": 5.0},  # exactly at the boundary: counts
        {"env_steps": 950, "eval_return": None},  # NaN stored as null: never counts
        {"env_steps": 1000},  # no eval, but it sets the largest step
    ]
    assert report.paper_metric(recs) == 5.0
    with pytest.raises(report.NoEvalError):
        report.paper_metric(recs[:1] + recs[2:])


def test_algorithm_names() -> None:
    assert names.algorithm_name("flow", "quantile") == "FP-DRL"
    assert names.algorithm_name("gaussian", "mean") == "SAC"
    assert names.algorithm_name("flow", "mean") == "flow+mean"
    assert names.algorithm_name("gaussian", "quantile") == "gaussian+quantile"
    # the baselines by their --algo, whatever their networks are called
    assert names.algorithm_name("deterministic", "mean", "td3") == "TD3"
    assert names.algorithm_name("sacflow", "mean", "sac-flow") == "SAC-Flow"
    assert names.algorithm_name("gaussian", "mean", "sac") == "SAC"
    assert names.variant_name({"actor": "gaussian", "critic": "dsac", "algo": "dsac-t",
                                "num_quantiles": 16}) == "DSAC-T"  # fmt: skip


def test_columns_in_table_1_order() -> None:
    cells = {a: [1.0] for a in ("DACER", "SAC", "TD3", "flow+mean", "FP-DRL", "DSAC-T")}
    head = report.markdown_table({"Ant-v4": cells}).splitlines()[0]
    assert head == "| Task | FP-DRL | DSAC-T | SAC | TD3 | DACER | flow+mean |"


def test_collect_groups_by_env_and_algorithm(runs: list[Path]) -> None:
    results = report.collect(runs)
    assert results == {
        "ant": {"FP-DRL": [12.0, 14.0, 16.0], "SAC": [9.0, 11.0]},
        "hopper": {"FP-DRL": [3.0, 5.0, 7.0], "SAC": [6.0, 10.0]},
    }
    mean, std = report.mean_std(results["hopper"]["SAC"])
    assert mean == 8.0 and std == pytest.approx(math.sqrt(8.0))


def test_runs_that_differ_in_a_setting_are_variants_not_seeds(tmp_path: Path) -> None:
    # seeds 0 and 1 of the default, a policy delay, and two traces (neither the default):
    # only the first two are seeds of one variant; intervals and step counts do not count
    # (hopper's preset sets none of these: the defaults are Config's)
    fp = dict(env="hopper", actor="flow", critic="quantile", records=curve(1, 2))
    dirs = [
        write_run(tmp_path, "a", seed=0, policy_delay=1, trace="auto", eval_every=100, **fp),
        write_run(tmp_path, "b", seed=1, policy_delay=1, trace="auto", total_steps=900, **fp),
        write_run(tmp_path, "c", seed=0, policy_delay=2, trace="auto", **fp),
        write_run(tmp_path, "d", seed=0, policy_delay=1, trace="hutchinson2", **fp),
        write_run(tmp_path, "e", seed=0, policy_delay=1, trace="hutchinson2", flow_steps=7, **fp),
    ]
    assert report.collect(dirs) == {
        "hopper": {
            "FP-DRL": [2.0, 2.0],
            "FP-DRL (policy_delay=2)": [2.0],
            "FP-DRL (trace=hutchinson2)": [2.0],
            "FP-DRL (K=7)": [2.0],
        }
    }
    two = [write_run(tmp_path, t, seed=0, trace=t, **fp) for t in ("exact", "logdet")]
    assert set(report.collect(two)["hopper"]) == {"FP-DRL (trace=exact)", "FP-DRL (trace=logdet)"}


def test_a_variant_is_named_by_where_it_leaves_its_command_not_configs_defaults(
    tmp_path: Path,
) -> None:
    # ant's preset has LayerNorm critics (Config: plain) and K = 2; td3 delays its actor by 2
    # (Config: 1): the runs of the default commands are unnamed, the ones that undo them named
    from fpdrl_mjx.algos import defaults
    from fpdrl_mjx.config import Config
    from fpdrl_mjx.presets import preset_for

    ant = {**Config().to_dict(), **preset_for("ant", None), "records": curve(1, 2)}
    ant.pop("seed")
    dirs = [
        write_run(tmp_path, "preset", seed=0, **ant),
        write_run(tmp_path, "plain", seed=0, **{**ant, "critic_layer_norm": False}),
        write_run(tmp_path, "td3", seed=0, **{**ant, **defaults("td3")}),
        write_run(tmp_path, "td3_1", seed=0, **{**ant, **defaults("td3"), "policy_delay": 1}),
        write_run(tmp_path, "k4", seed=0, **{**ant, "flow_steps": Config.flow_steps}),
    ]
    assert report.collect(dirs) == {
        "ant": {
            "FP-DRL": [2.0],
            "FP-DRL (critic_layer_norm=False)": [2.0],
            f"FP-DRL (K={Config.flow_steps})": [2.0],
            "TD3": [2.0],
            "TD3 (policy_delay=1)": [2.0],
        }
    }
    # --preset paper's runs are measured from the paper's values
    paper = {**Config().to_dict(), **preset_for("ant", "paper"), "preset": "paper"}
    paper.pop("seed")
    assert names.distinguishing_settings(
        [paper, {**paper, "critic_layer_norm": True}], ["a", "a"]
    ) == [[], ["critic_layer_norm=True"]]


def test_only_the_baselines_bring_defaults_of_their_own() -> None:
    # command_defaults loads the algorithms (JAX) only for names.BASELINES: the others set
    # nothing beyond their networks
    from fpdrl_mjx.algos import ALGOS, defaults

    for name in set(ALGOS) - set(names.BASELINES):
        assert set(defaults(name)) <= {"algo", "actor", "critic"}, name


def test_markdown_table_exact(runs: list[Path]) -> None:
    table = report.markdown_table(report.collect(runs))
    head, footnote = table.split("\n\n")
    assert head + "\n" == EXPECTED_TABLE
    assert "last 10%" in footnote and "sample std" in footnote


def test_markdown_table_single_seed_and_missing_cell() -> None:
    table = report.markdown_table({"point": {"flow+mean": [1.5]}, "ant": {"SAC": [2.0, 4.0]}})
    assert table.splitlines()[:4] == [
        "| Task | SAC | flow+mean |",
        "| --- | --- | --- |",
        "| ant | **3.0 ± 1.4** (n=2) | — |",
        "| point | — | **1.5** (n=1) |",
    ]


def test_cli_prints_the_table(runs: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert report.main([str(d) for d in runs]) == 0
    out, err = capsys.readouterr()
    assert out.startswith(EXPECTED_TABLE) and err == ""


def test_multi_seed_metrics_file(tmp_path: Path) -> None:
    recs = [{**r, "seed": s} for s, (a, b) in enumerate([(1, 2), (4, 3)]) for r in curve(a, b)]
    run = write_run(tmp_path, "multi", env="ant", actor="flow", critic="mean", seed=0, records=recs)
    assert report.collect([run]) == {"ant": {"flow+mean": [2.0, 4.0]}}


def test_run_without_a_late_eval_is_skipped_with_a_warning(
    runs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    early = [r for r in curve(1, 1) if r["env_steps"] <= 800] + [{"env_steps": 1000}]
    bad = write_run(
        tmp_path, "no-late-eval", env="ant", actor="flow", critic="quantile", seed=7, records=early
    )
    assert report.main([str(d) for d in runs] + [str(bad)]) == 0
    out, err = capsys.readouterr()
    assert out.startswith(EXPECTED_TABLE)  # the skipped run changes nothing
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "no-late-eval" in lines[0]
    assert report.main([str(bad)]) == 1  # nothing left to tabulate


def test_unfinished_run_warns_but_counts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = write_run(
        tmp_path,
        "short",
        env="ant",
        actor="flow",
        critic="quantile",
        seed=0,
        records=curve(1, 2),
        total_steps=5000,
    )
    assert report.collect([run]) == {"ant": {"FP-DRL": [2.0]}}
    assert "total_steps" in capsys.readouterr().err


def timed(evals: list[tuple[float, float]], last_wall_s: float) -> list[dict[str, Any]]:
    """(wall_time_s, eval_return) records, then a training-only record at last_wall_s."""
    recs = [{"env_steps": 100 * (i + 1), "wall_time_s": w, "eval_return": r}
            for i, (w, r) in enumerate(evals)]  # fmt: skip
    return recs + [{"env_steps": 100 * (len(evals) + 1), "wall_time_s": last_wall_s}]


def test_best_by_minutes_counts_only_the_evals_logged_by_then() -> None:
    recs = timed([(50.0, 3.0), (110.0, 9.0), (125.0, 5.0), (200.0, 40.0)], 600.0)
    recs.insert(1, {"env_steps": 150, "wall_time_s": 70.0, "eval_return": None})  # NaN eval
    assert report.best_by_minutes(recs, 2) == 9.0  # 110 s <= 120 s; the 125-s eval is not
    assert report.best_by_minutes(recs, 3.5) == 40.0
    with pytest.raises(report.NoEvalError, match="by 0.5 minutes"):
        report.best_by_minutes(recs, 0.5)
    # An eval whose result came out later (beside training) counts from when it was in.
    recs[2]["eval_wall_time_s"] = 121.0
    assert report.best_by_minutes(recs, 2) == 3.0


def test_cli_at_minutes_one_table_each_and_a_short_run_warned(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    kw = dict(env="ant", critic="quantile", actor="flow")
    f0, f1 = (
        timed([(60, 10), (300, 30), (500, 50)], 560),
        timed([(60, 20), (290, 40), (530, 90)], 560),
    )
    runs = [
        write_run(tmp_path, "f0", seed=0, records=f0, **kw),
        write_run(tmp_path, "f1", seed=1, records=f1, **kw),
        write_run(tmp_path, "s0", env="ant", actor="gaussian", critic="mean", seed=0,
                  records=timed([(40, 5), (250, 60)], 280)),
    ]  # fmt: skip
    assert report.main([str(d) for d in runs] + ["--at-minutes", "5", "9"]) == 0
    out, err = capsys.readouterr()
    five, nine = out.split("By 9 minutes of wall-clock:")
    assert five.startswith("By 5 minutes of wall-clock:")
    assert "| ant | 35.0 ± 7.1 (n=2) | **60.0** (n=1) |" in five  # 30 and 40; 60
    assert "| ant | **70.0 ± 28.3** (n=2) | 60.0 (n=1) |" in nine  # 50 and 90; 60
    assert "by 5 minutes of wall-clock, compile included" in five
    assert err.count("warning:") == 2 and "s0: ran 4.7 of the 5 minutes" in err  # and of the 9
    # before the first eval (a GPU run's compile): said, and the later tables still printed
    assert report.main([str(d) for d in runs] + ["--at-minutes", "0.5", "5"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("By 0.5 minutes of wall-clock:\n\nNo eval yet.\n") and "| ant |" in out
    assert report.main([str(runs[0]), "--at-minutes", "0.5"]) == 1


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_cli_at_minutes_refuses_what_is_not_a_duration(
    runs: list[Path], value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert report.main([str(runs[0]), "--at-minutes", value]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --at-minutes takes positive numbers of minutes"


def test_missing_dir_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert report.main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "nope" in err


def test_missing_metrics_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "config.json").write_text('{"env": "ant", "actor": "flow", "critic": "mean"}')
    assert report.main([str(tmp_path / "r")]) == 2
    assert "metrics.jsonl" in capsys.readouterr().err


def test_module_entry_point(tmp_path: Path) -> None:
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "fpdrl_mjx.report", str(tmp_path / "missing")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
