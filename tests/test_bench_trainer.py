"""bench/_trainer.py's runner of several `run.py` processes at once (the runs here stop at the
argument check: what is tested is the order, the callback and the error line, not training)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import _trainer as T  # noqa: E402


def test_train_all_keeps_the_jobs_order_and_reports_each_run(tmp_path):
    jobs = [(env, tmp_path / env, ["--seed", "0"]) for env in ("nope-a", "nope-b", "nope-c")]
    seen = []
    out = T.train_all(jobs, parallel=2, done=lambda i, t: seen.append((i, t.rc)))
    assert [t.cmd[t.cmd.index("--env") + 1] for t in out] == ["nope-a", "nope-b", "nope-c"]
    assert sorted(seen) == [(0, 2), (1, 2), (2, 2)]  # argparse's exit status, once per job
    assert all(t.error.startswith("error: --env: got 'nope-") for t in out)
    assert all(t.records == [] for t in out)
    assert not any(run_dir.exists() for _, run_dir, _ in jobs)  # refused before any run dir


def test_train_all_refuses_a_parallel_below_one(tmp_path):
    with pytest.raises(ValueError, match="parallel must be >= 1"):
        T.train_all([("ant", tmp_path / "r", [])], parallel=0)


def test_runs_sharing_the_card_each_take_their_part_of_its_memory(tmp_path, monkeypatch):
    fractions = []

    def fake_run(cmd, env, **kw):
        fractions.append(env.get("XLA_PYTHON_CLIENT_MEM_FRACTION"))
        return T.subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    monkeypatch.setattr(T.subprocess, "run", fake_run)
    T.train_all([("ant", tmp_path / str(i), []) for i in range(3)], parallel=3)
    T.train_all([("ant", tmp_path / "alone", [])], parallel=4)
    assert fractions == ["0.300"] * 3 + [None]  # alone: JAX's own default


def test_a_run_past_its_timeout_reports_its_last_stderr_line(tmp_path, monkeypatch):
    def fake_run(cmd, timeout, **kw):
        raise T.subprocess.TimeoutExpired(cmd, timeout, stderr=b"compiling\r chunk 1/8 \n")

    monkeypatch.setattr(T.subprocess, "run", fake_run)
    t = T.train("ant", tmp_path / "r", timeout=1.0)
    assert (t.rc, t.error) == (-1, "timed out; last stderr line: chunk 1/8")
