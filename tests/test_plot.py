"""Tests for fpdrl_mjx.plot: grouping runs by label, aggregation, PNG output and the CLI."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from fpdrl_mjx.plot import aggregate, load_curves, main, plot_runs, run_label

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()[:24]
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _write_run(
    run_dir: Path, config: dict, records: list[dict], *, with_config: bool = True
) -> Path:
    run_dir.mkdir(parents=True)
    if with_config:
        (run_dir / "config.json").write_text(json.dumps(config))
    with open(run_dir / "metrics.jsonl", "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    return run_dir


def _records(seed: int, n: int = 6, scale: float = 1.0) -> list[dict]:
    out = []
    for i in range(1, n + 1):
        out.append({"env_steps": i * 1000, "loss": 0.1, "wall_time_s": i * 30.0 + seed})
        # Eval only every other record, as a trainer would log it.
        if i % 2 == 0:
            out.append(
                {"env_steps": i * 1000, "eval_return": scale * i + seed, "wall_time_s": i * 30.0}
            )
    return out


@pytest.fixture
def runs(tmp_path: Path) -> list[Path]:
    cfg_a = {"env": "hopper", "actor": "flow", "critic": "quantile", "seed": 0}
    cfg_b = {"env": "hopper", "actor": "gauss", "critic": "mse", "seed": 0}
    dirs = [_write_run(tmp_path / f"a_s{s}", {**cfg_a, "seed": s}, _records(s)) for s in range(3)]
    dirs.append(_write_run(tmp_path / "b_s0", cfg_b, _records(0, scale=2.0)))
    return dirs


def test_plot_runs_png(runs: list[Path], tmp_path: Path) -> None:
    out = plot_runs(runs, tmp_path / "out" / "curves.png", dpi=100, figsize=(10, 4))
    assert out.is_file()
    assert _png_size(out) == (1000, 400)
    out2 = plot_runs(runs, tmp_path / "small.png", dpi=50, figsize=(6, 3))
    assert _png_size(out2) == (300, 150)


def test_grouping_by_default_label(runs: list[Path]) -> None:
    groups = load_curves(runs)
    assert list(groups) == ["hopper flow+quantile", "hopper gauss+mse"]
    assert len(groups["hopper flow+quantile"]) == 3
    curve = groups["hopper gauss+mse"][0]
    # Only eval records are kept; wall-clock is in minutes.
    np.testing.assert_array_equal(curve.env_steps, [2000, 4000, 6000])
    np.testing.assert_array_equal(curve.eval_return, [4.0, 8.0, 12.0])
    np.testing.assert_allclose(curve.wall_min, [1.0, 2.0, 3.0])


def test_runs_that_differ_in_a_setting_are_groups_of_their_own(tmp_path: Path) -> None:
    cfg = {"env": "ant", "actor": "flow", "critic": "quantile", "policy_delay": 1}
    dirs = [_write_run(tmp_path / f"s{s}", {**cfg, "seed": s, "eval_every": 10 * s}, _records(s))
            for s in range(2)]  # fmt: skip
    dirs.append(_write_run(tmp_path / "d2", {**cfg, "seed": 0, "policy_delay": 2}, _records(0)))
    groups = load_curves(dirs)
    assert {k: len(v) for k, v in groups.items()} == {
        "ant flow+quantile": 2,
        "ant flow+quantile policy_delay=2": 1,
    }


def test_label_by_key_and_dir_name_fallback(runs: list[Path], tmp_path: Path) -> None:
    assert list(load_curves(runs, label_key="seed")) == ["0", "1", "2"]
    bare = _write_run(tmp_path / "bare", {}, _records(0), with_config=False)
    assert list(load_curves([bare])) == ["bare"]
    assert run_label({"env": "ant"}, "d") == "ant"


def test_multi_seed_file(tmp_path: Path) -> None:
    records = []
    for step in (1000, 2000, 3000):
        for seed in (0, 1):
            records.append({"env_steps": step, "seed": seed, "eval_return": step / 1000 + seed})
    run = _write_run(tmp_path / "multi", {"env": "ant", "actor": "flow", "critic": "q"}, records)
    groups = load_curves([run])
    assert list(groups) == ["ant flow+q"]
    curves = groups["ant flow+q"]
    assert len(curves) == 2
    np.testing.assert_array_equal(curves[1].eval_return, [2.0, 3.0, 4.0])
    assert np.isnan(curves[0].wall_min).all()  # no wall_time_s: steps panel only
    assert _png_size(plot_runs([run], tmp_path / "m.png")) == (1000, 400)


def test_aggregate_mean_and_band_on_common_grid() -> None:
    xs = [np.array([0.0, 10.0]), np.array([0.0, 5.0, 10.0]), np.array([0.0, 5.0])]
    ys = [np.array([0.0, 10.0]), np.array([2.0, 2.0, 2.0]), np.array([4.0, 4.0])]
    grid, mean, lo, hi = aggregate(xs, ys)
    np.testing.assert_array_equal(grid, [0.0, 5.0, 10.0])
    np.testing.assert_allclose(mean, [2.0, (5.0 + 2.0 + 4.0) / 3, 6.0])  # 3rd run ends at 5
    np.testing.assert_allclose(lo, [0.0, 2.0, 2.0])
    np.testing.assert_allclose(hi, [4.0, 5.0, 10.0])


def test_cli_ok(runs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.png"
    assert main([str(d) for d in runs] + ["-o", str(out), "--label-by", "actor"]) == 0
    assert _png_size(out) == (1000, 400)
    assert capsys.readouterr().out.strip() == str(out)


def test_cli_missing_dir_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main([str(tmp_path / "nope"), "-o", str(tmp_path / "x.png")])
    assert code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "metrics.jsonl" in err
    assert "Traceback" not in err
    assert not (tmp_path / "x.png").exists()
