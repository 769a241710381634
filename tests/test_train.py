"""The trainer end to end: learning, bit-exact resume, kill -9 and SIGTERM safety, eval from a
checkpoint, the divergence guard, NaN physics and the run dir's outputs.

Everything but the learning test runs on the `point` toy env with TINY networks (test_loop.py).
Each train() builds fresh programs, and the subprocesses start from nothing, but all of them
compile the same few XLA programs, each once: the session's persistent compilation cache
(conftest.py) serves the rest, in process and in the run.py processes alike.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_loop import TINY, CountingEnv, Run, tiny

import envs
from fpdrl_mjx import __version__, cli, commands, compiling, eval_queue, loop, train
from fpdrl_mjx import beside as train_beside
from fpdrl_mjx.checkpoint import TMP_SUFFIX, Checkpointer
from fpdrl_mjx.config import Config, RunControl, flag
from fpdrl_mjx.eval_queue import EvalQueue
from fpdrl_mjx.metrics import read_metrics
from fpdrl_mjx.presets import preset_for
from fpdrl_mjx.progress import Progress
from fpdrl_mjx.records import TIMING_KEYS, Diverged, entropy_gap_note
from fpdrl_mjx.setup import Setup, chunk_lengths, setup

REPO = Path(__file__).resolve().parents[1]
CHUNK = TINY["log_every"]  # env steps of one chunk: 4 envs x 16 iterations
assert CHUNK == TINY["num_envs"] * 16


def pcfg(run_dir: Path | str, **kw) -> Config:
    """The point config of these tests: 6 chunks, evals after chunks 3 and 6, checkpoints at the
    same steps. Only fields outside the compiled programs vary between tests."""
    base = dict(total_steps=6 * CHUNK, eval_every=3 * CHUNK, checkpoint_every=3 * CHUNK)
    return tiny(run_dir=str(run_dir), **{**base, **kw})


def flags(cfg: Config) -> list[str]:
    """argv that gives exactly `cfg` (every training field spelled out, over any preset)."""
    argv: list[str] = []
    for f in dataclasses.fields(Config):
        v = getattr(cfg, f.name)
        if v is None or v == ():
            continue
        if isinstance(v, bool):
            argv.append(flag(f.name) if v else "--no-" + flag(f.name)[2:])
        elif f.name == "sweep":  # repeated: --sweep A=1,2 --sweep B=3,4
            argv += [x for spec in v for x in (flag(f.name), spec)]
        elif isinstance(v, tuple):
            argv += [flag(f.name), *map(str, v)]
        else:
            argv += [flag(f.name), str(v)]
    return argv


def steps_on_disk(run_dir: Path | str) -> list[int]:
    """Complete checkpoints (Orbax renames `<step>.orbax-checkpoint-tmp` to `<step>` when done)."""
    return sorted(
        int(p.name) for p in (Path(run_dir) / "checkpoints").iterdir() if p.name.isdigit()
    )


def without_timing(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]


def assert_trees_equal(a, b) -> None:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def subprocess_env(jax_cache: Path) -> dict[str, str]:
    return {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_COMPILATION_CACHE_DIR": str(jax_cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }


@pytest.fixture(scope="module")
def run_a(tmp_path_factory, jax_cache):
    """One finished point run straight through (6 chunks), shared by the tests below."""
    cfg = pcfg(tmp_path_factory.mktemp("runs") / "a")
    return cfg, train.train(cfg, quiet=True)


# ------------------------------------------------------------------------------------- learning


@pytest.mark.slow
@pytest.mark.optimized
def test_learns_inverted_pendulum(tmp_path):
    """`--preset smoke` (a small velocity Transformer, the logdet density) for its first 2000 env
    steps: the eval at 400, before learning starts, is the same seed's untrained policy (the
    near-identity flow's mode: about the zero action, which scores 16-37 here); the last two
    evals must average three times that, and above 45. Seed 0 on this CPU, as the suite compiles
    it: 16.0, then 26.0 / 52.8 / 81.8 / 68.2 (and 55.0 at 2400)."""
    smoke = preset_for("inverted_pendulum", "smoke")
    cfg = dataclasses.replace(
        Config(),
        **{**smoke, "total_steps": 2000},
        env="inverted_pendulum",
        preset="smoke",
        run_dir=str(tmp_path / "ip"),
    )
    assert (cfg.actor, cfg.critic, cfg.num_envs, cfg.batch_size) == ("flow", "quantile", 8, 64)
    assert (cfg.updates_per_step, cfg.learning_starts, cfg.eval_every) == (8, 500, 400)
    assert (cfg.d_model, cfg.num_layers, cfg.trace) == (32, 1, "logdet")
    r = train.train(cfg, quiet=True)
    assert [rec["env_steps"] for rec in r.records] == list(range(400, 2001, 400))
    for rec in r.records[1:]:  # the first chunk (400 steps) is all random actions
        for k in ("critic_loss", "actor_loss", "alpha_loss", "q_mean", "critic_grad_norm"):
            assert math.isfinite(rec[k]), (rec["env_steps"], k)
    assert math.isnan(r.records[0]["critic_loss"])  # no update yet: the untrained policy
    alpha = float(np.exp(r.state.learner.log_alpha))
    assert abs(alpha - cfg.init_alpha) > 1e-3, alpha
    assert r.records[0]["train_return"] < 15  # random actions
    evals = [rec["eval_return"] for rec in r.records]
    untrained, learned = evals[0], float(np.mean(evals[-2:]))
    assert untrained < 37 and learned >= max(3 * untrained, 45), evals
    assert steps_on_disk(cfg.run_dir) == [2000]  # a Brax MJX state checkpoints (zero-size leaves)


# ------------------------------------------------------------------------------------- resume


def test_entropy_gap_note():
    # Silent while the estimate and the true entropy agree, or before there is one (nan).
    assert entropy_gap_note({"entropy": 1.5, "entropy_true": -3.4}) is None
    assert entropy_gap_note({"entropy": float("nan"), "entropy_true": 1.0}) is None
    assert entropy_gap_note({"alpha": 0.1}) is None
    note = entropy_gap_note({"entropy": 11.9, "entropy_true": -18.3})  # ant, H200
    assert note is not None and "\n" not in note
    assert "(11.9 nats) is 30.2 nats above the policy's true entropy (-18.3)" in note
    assert "--actor-log-prob exact" in note and "--trace logdet" in note
    low = entropy_gap_note({"entropy": -10.0, "entropy_true": -2.0})
    assert low is not None and "8.0 nats below" in low
    # Under --actor-log-prob exact the losses' entropy is the true one; the target's estimate
    # (entropy_estimate) can still part from it, and gets its own note.
    exact = {"entropy": -8.0, "entropy_true": -8.1}
    assert entropy_gap_note({**exact, "entropy_estimate": -4.0}) is None
    target = entropy_gap_note({**exact, "entropy_estimate": -1.0})
    assert target is not None and "\n" not in target
    assert "the critic target's entropy estimate (--trace) (-1.0 nats) is 7.1 nats above" in target
    assert "--trace logdet" in target
    gamed = {"entropy": 11.9, "entropy_true": -18.3, "entropy_estimate": 11.9}
    both = entropy_gap_note(gamed)
    assert both is not None and both.startswith("note: the entropy the losses use")


def test_an_eval_due_while_its_program_compiles_runs_later_on_that_policy(
    run_a, tmp_path, monkeypatch
):
    """The eval program not ready at the first eval (after chunk 3) until after chunk 5:
    training goes on, that eval runs then on chunk 3's policy and key, and the records, in
    metrics.jsonl too, are the blocking run's (run_a)."""
    cfg_a, a = run_a
    checks: list[int] = []
    monkeypatch.setattr(
        compiling.BackgroundProgram, "ready", lambda self: checks.append(1) or len(checks) > 3
    )
    batches: list[list[int]] = []

    class Spy(EvalQueue):
        def take(self, *args, **kwargs):
            out = super().take(*args, **kwargs)
            batches.append([recs[0]["env_steps"] for recs in out])
            return out

    monkeypatch.setattr(train, "EvalQueue", Spy)
    shown: list[tuple[int, float | None]] = []  # (env steps, eval return) of each update
    lines: list[str] = []

    class Console(Progress):  # a console's, whatever the run's quiet says; lines kept
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **{**kwargs, "enabled": True, "interactive": False})

        def update(self, env_steps, info=None):
            super().update(env_steps, info)
            shown.append((env_steps, self._latest.get("eval_return")))

        def log_line(self, msg):
            lines.append(msg)

    monkeypatch.setattr(train, "Progress", Console)
    cfg = dataclasses.replace(cfg_a, run_dir=str(tmp_path / "late"), checkpoint_every=0)
    late = train.train(cfg, quiet=True)
    c = CHUNK
    assert batches == [[c], [2 * c], [], [], [3 * c, 4 * c, 5 * c], [6 * c]]
    # The console shows every chunk at its end, held or not, and the late eval once it has run.
    late_eval = next(r["eval_return"] for r in late.records if "eval_return" in r)
    assert shown[:5] == [(c, None), (2 * c, None), (3 * c, None), (4 * c, None), (5 * c, late_eval)]
    assert [k for k, _ in shown] == [c * k for k in range(1, 7)]
    held = [m for m in lines if m.startswith("the eval at")]
    assert held == [
        f"the eval at env step {3 * c} runs once its program has compiled; training goes on"
    ]
    np.testing.assert_equal(without_timing(late.records), without_timing(a.records))
    on_disk = read_metrics(Path(cfg.run_dir) / "metrics.jsonl")
    assert [r["env_steps"] for r in on_disk] == [c * k for k in range(1, 7)]
    evals = {r["env_steps"]: r["eval_return"] for r in a.records if "eval_return" in r}
    assert sorted(evals) == [3 * c, 6 * c]
    assert {r["env_steps"]: r["eval_return"] for r in on_disk if "eval_return" in r} == evals


def spy_beside_evals(monkeypatch, num_envs: int) -> tuple[list[int], list[int]]:
    """The env steps at which a run reads a slot beside training, and at which it runs the eval
    program, each in order (lists filled as the run goes)."""
    reads: list[int] = []
    programs: list[int] = []
    at = {}
    results, run_eval = train_beside.results, eval_queue.run_eval
    monkeypatch.setattr(train_beside, "results", lambda *a: reads.append(at["s"]) or results(*a))
    monkeypatch.setattr(eval_queue, "run_eval", lambda *a: programs.append(at["s"]) or run_eval(*a))

    class Spy(EvalQueue):
        def read_done(self, state, iters_done):  # every read and run comes after one
            at["s"] = iters_done * num_envs
            return super().read_done(state, iters_done)

    monkeypatch.setattr(train, "EvalQueue", Spy)
    return reads, programs


def test_evals_beside_training_return_the_programs_and_leave_training_as_it_was(
    run_a, tmp_path, monkeypatch
):
    """--eval-beside on the point config for 12 chunks, an eval and a checkpoint every 3 (an
    episode of 50 steps takes 4 chunks of 16; 2 slots): the evals due at 3 and 6 chunks are read
    from their slots (at 7 and 10), the checkpoints keeping them in flight; the one at 9 cannot
    end before the run does and runs in the eval program on its slot's frozen policy, the last
    (12) in the program as always. Training's records are the same run's without the eval rows
    (run_a, to 6 chunks), and so are its evals. A crash after the checkpoint at 6 chunks (on
    disk: the records to 2 chunks, the rest held for the eval due at 3) resumes from it into the
    same run: the held records come from the checkpoint, the two evals from the restored slots."""
    cfg_a, a = run_a
    c = CHUNK
    reads, programs = spy_beside_evals(monkeypatch, cfg_a.num_envs)
    run_dir = tmp_path / "beside"
    cfg = dataclasses.replace(cfg_a, run_dir=str(run_dir), total_steps=12 * c, eval_beside=True)
    assert cfg.eval_slots() == 2 and cfg.checkpoint_every == 3 * c
    b = train.train(cfg, quiet=True)
    assert reads == [7 * c, 10 * c] and programs == [12 * c, 12 * c]
    # The same numbers up to rounding: the physics batch is 8 rows, not 4 (XLA:CPU's loops
    # over them may split and fuse their floats differently).
    for got, want in zip(without_timing(b.records[:6]), without_timing(a.records), strict=True):
        assert got.keys() == want.keys()
        np.testing.assert_allclose([got[k] for k in want], list(want.values()), rtol=1e-5)
    on_disk = read_metrics(run_dir / "metrics.jsonl")
    assert [r["env_steps"] for r in on_disk] == [c * k for k in range(1, 13)]
    assert [r["env_steps"] for r in on_disk if "eval_return" in r] == [3 * c, 6 * c, 9 * c, 12 * c]
    wall = {r["env_steps"]: r["wall_time_s"] for r in on_disk}
    known = {r["env_steps"]: r["eval_wall_time_s"] for r in on_disk if "eval_return" in r}
    assert wall[7 * c] < known[3 * c] < wall[8 * c] and wall[10 * c] < known[6 * c] < wall[11 * c]
    assert known[9 * c] > wall[12 * c] and known[12 * c] > wall[12 * c]  # the program's, at the end

    crashed = tmp_path / "crashed"
    shutil.copytree(run_dir, crashed)
    for step in (9 * c, 12 * c):
        shutil.rmtree(crashed / "checkpoints" / str(step))
    lines = (crashed / "metrics.jsonl").read_text().splitlines(keepends=True)
    (crashed / "metrics.jsonl").write_text("".join(lines[:2]))
    reads.clear(), programs.clear()
    cfg_crashed = dataclasses.replace(cfg, run_dir=str(crashed))
    rest = train.train(cfg_crashed, RunControl(restore=str(crashed)), quiet=True)
    assert reads == [7 * c, 10 * c] and programs == [12 * c, 12 * c]
    assert_trees_equal(rest.state, b.state)
    assert without_timing(read_metrics(crashed)) == without_timing(on_disk)


def test_an_eval_due_as_a_slot_ends_takes_that_slot(run_a, tmp_path, monkeypatch):
    """Evals every 2 chunks, an episode of 50 steps (4 chunks of 16), 2 slots: the eval due at
    6 chunks takes slot 0, read at that chunk end first, not the eval program; at the run's end
    (8) the slot not yet done and the last eval run in the program."""
    cfg_a, _ = run_a
    c = CHUNK
    reads, programs = spy_beside_evals(monkeypatch, cfg_a.num_envs)
    cfg = dataclasses.replace(
        cfg_a, run_dir=str(tmp_path / "r"), total_steps=8 * c, eval_every=2 * c, eval_beside=True
    )
    assert cfg.eval_slots() == 2
    r = train.train(cfg, quiet=True)
    assert reads == [6 * c, 8 * c] and programs == [8 * c, 8 * c]
    assert [x["env_steps"] for x in r.records if "eval_return" in x] == [2 * c, 4 * c, 6 * c, 8 * c]


def test_an_eval_beside_training_is_read_once_its_episodes_have_ended():
    """Before its slot's episode length is up where every row has finished its first episode,
    not before; its returns and lengths are the slot's rows'."""
    slots, e = 2, 3
    rows = lambda *v: jnp.asarray(v, jnp.float32)
    ev = train_beside.EvalSlots(
        env=None, actor=None, obs_norm=None, steps=jnp.asarray([7, 50], jnp.int32),
        finished=jnp.asarray([True, True, False, True, True, True]),
        ret=rows(1.0, 2.0, 0.0, -4.0, -5.0, -6.0), length=rows(5, 6, 0, 7, 8, 9),
    )  # fmt: skip
    assert ev.ret.shape == (slots * e,)
    q = EvalQueue(tiny(run_dir="unused"), None)
    q.add_beside([{"env_steps": 64}], 1, jax.random.PRNGKey(0), done_at=500)
    q.add([{"env_steps": 128}])
    q.add_beside([{"env_steps": 192}], 0, jax.random.PRNGKey(1), done_at=548)
    state = types.SimpleNamespace(evals=ev)
    out = q.take(state=state, iters_done=100)  # slot 1 all finished, slot 0 not
    assert [recs[0]["env_steps"] for recs in out] == [64, 128] and q.busy_slots() == {0}
    assert out[0][0]["eval_return"] == -5.0 and out[0][0]["eval_length"] == 8.0
    assert q.take(state=state, iters_done=547) == []
    (late,) = q.take(state=state, iters_done=548)  # its episode length is up
    assert late[0]["eval_return"] == 1.0 and late[0]["eval_episodes"] == 3


def test_an_eval_beside_training_frees_its_slot_once_read_though_earlier_records_wait():
    """A slot whose episodes have ended is read at the next chunk end, so the eval due then can
    take it, while an eval before it in the queue still waits for the eval program's compile;
    the records go out in order, each eval with the clock when its result was in."""

    class Compiling:
        ready = lambda self: False  # noqa: E731

    cfg = pcfg("unused", eval_every=2 * CHUNK, eval_beside=True)
    assert cfg.eval_slots() == 2
    ev = train_beside.EvalSlots(
        env=None, actor=None, obs_norm=None, steps=jnp.asarray([50, 50], jnp.int32),
        finished=jnp.asarray([False] * 4), ret=jnp.arange(4.0), length=jnp.full((4,), 50.0),
    )  # fmt: skip
    policy = types.SimpleNamespace(learner=types.SimpleNamespace(actor={}), obs_norm={})
    now = [7.5]
    q = EvalQueue(cfg, Compiling(), clock=lambda: now[0])
    q.add([{"env_steps": 64}], policy, jax.random.PRNGKey(0))  # waits for the program
    q.add_beside([{"env_steps": 128}], 0, jax.random.PRNGKey(1), done_at=82)
    q.add_beside([{"env_steps": 256}], 1, jax.random.PRNGKey(2), done_at=114)
    assert q.free_slot() is None
    state = types.SimpleNamespace(evals=ev)
    q.read_done(state, iters_done=96)  # slot 0's episode length is up, slot 1's not
    assert q.free_slot() == 0 and q.busy_slots() == {1}
    assert q.take(state=state, iters_done=96) == [] and q.waiting_for_program()
    now[0] = 9.0
    pending = q.pending()  # a checkpoint now keeps slot 0's results with its records
    assert pending[1]["records"][0]["eval_return"] == 0.5 and "slot" not in pending[1]
    assert pending[1]["records"][0]["eval_wall_time_s"] == 7.5 and pending[2]["slot"] == 1
    out = q.take(run=False)  # a failed run: the program's eval never ran
    assert [recs[0]["env_steps"] for recs in out] == [64, 128, 256]
    assert "eval_return" not in out[0][0] and "eval_return" not in out[2][0]
    assert out[1][0]["eval_return"] == 0.5 and out[1][0]["eval_wall_time_s"] == 7.5


def test_a_failed_runs_held_records_go_out_without_their_evals():
    class Compiling:
        def ready(self):
            return False

        def __call__(self, *args):
            raise AssertionError("a held eval ran")

    state = types.SimpleNamespace(
        learner=types.SimpleNamespace(actor={"w": jnp.ones(3)}), obs_norm={"mean": jnp.zeros(2)}
    )
    q = EvalQueue(tiny(run_dir="unused"), Compiling())
    q.add([{"env_steps": 64}], state, jax.random.PRNGKey(0))
    q.add([{"env_steps": 128}])
    assert q.take() == [] and q.holding
    assert q.take(run=False) == [[{"env_steps": 64}], [{"env_steps": 128}]]
    assert not q.holding and q.last_eval is None


def test_resume_is_bit_for_bit(run_a, tmp_path):
    cfg_a, a = run_a
    cfg_b = dataclasses.replace(cfg_a, run_dir=str(tmp_path / "b"))
    first = train.train(cfg_b, quiet=True, stop_after_chunks=2)
    assert first.interrupted and int(first.state.env_steps) == 2 * CHUNK
    assert steps_on_disk(cfg_b.run_dir) == [2 * CHUNK]
    rest = train.train(cfg_b, RunControl(restore=cfg_b.run_dir), quiet=True)
    assert not rest.interrupted and int(rest.state.env_steps) == 6 * CHUNK

    assert_trees_equal(a.state, rest.state)
    # In memory (NaN train_return of chunks without a finished episode compares equal) ...
    np.testing.assert_equal(without_timing(first.records + rest.records), without_timing(a.records))
    # ... and on disk (NaN is null there).
    recs_a, recs_b = read_metrics(cfg_a.run_dir), read_metrics(cfg_b.run_dir)
    assert without_timing(recs_b) == without_timing(recs_a)
    assert [r["env_steps"] for r in recs_b] == [CHUNK * i for i in range(1, 7)]
    with_eval = [r["env_steps"] for r in recs_b if "eval_return" in r]
    assert with_eval == [3 * CHUNK, 6 * CHUNK]  # one eval after the resume, one at the end
    assert steps_on_disk(cfg_b.run_dir) == [2 * CHUNK, 3 * CHUNK, 6 * CHUNK]


def test_max_minutes_stops_after_the_chunk_past_the_budget(run_a, tmp_path):
    """The budget counts setup, init and compile (here alone past it): one chunk, then eval +
    save; the clock's start is the run's setup (its programs' tracing counts)."""
    cfg = dataclasses.replace(run_a[0], run_dir=str(tmp_path / "m"))
    r = train.train(cfg, RunControl(max_minutes=1e-6), quiet=True)
    assert r.interrupted and int(r.state.env_steps) == CHUNK
    recs = read_metrics(cfg.run_dir)
    assert [x["env_steps"] for x in recs] == [CHUNK] and "eval_return" in recs[0]
    first = recs[0]
    assert first["wall_time_s"] >= first["start_s"] >= first["setup_s"] + first["compile_s"]
    assert first["setup_s"] > 0 and first["compile_s"] > 0
    assert steps_on_disk(cfg.run_dir) == [CHUNK]


def test_a_run_stops_at_the_steps_it_was_given(tmp_path):
    """Below one chunk (--log-every): one chunk as long as the run. Ending inside a chunk: whole
    chunks, then a shorter last one (its own program). Steps are whole vectorised steps."""
    # (the Gaussian actor: how long a run is does not depend on the actor, and it compiles ~3x
    # faster than the flow on a CPU)
    short = train.train(
        pcfg(tmp_path / "short", total_steps=40, learning_starts=40, actor="gaussian"), quiet=True
    )
    assert [r["env_steps"] for r in short.records] == [40] and int(short.state.env_steps) == 40
    tail = train.train(pcfg(tmp_path / "tail", total_steps=2 * CHUNK + 38, actor="gaussian"),
                       quiet=True)  # fmt: skip
    assert [r["env_steps"] for r in tail.records] == [CHUNK, 2 * CHUNK, 2 * CHUNK + 40]
    assert "eval_return" in tail.records[-1] and steps_on_disk(tmp_path / "tail")[-1] == 168


def test_start_notes_say_what_only_chunk_ends_can_honour():
    notes = train.start_notes(pcfg("x", eval_every=CHUNK // 2, checkpoint_every=CHUNK))
    assert len(notes) == 1 and "--eval-every 32 is below one chunk (64 env steps" in notes[0]
    gpu_sized = train.start_notes(dataclasses.replace(pcfg("x"), num_envs=2048))[0]
    assert "GPU-sized run" in gpu_sized and "--preset smoke" in gpu_sized
    (beside,) = train.start_notes(pcfg("x", eval_beside=True))
    assert beside.startswith("note: --eval-beside steps 2 x 2 eval envs beside the 4 training")
    # the ant preset's evals beside training, dropped where the run cannot take them (cli)
    for argv, why in (
        (["--num-devices", "2"], "it runs on 2 devices"),
        (["--no-eval-deterministic"], "its evals sample their actions"),
    ):
        ant = cli.parse(["--env", "ant", *argv])[0]
        (dropped,) = [n for n in train.start_notes(ant) if "preset steps its evals" in n]
        assert f"the ant preset steps its evals beside training, but {why}" in dropped
    for argv in ([], ["--no-eval-beside"], ["--eval-episodes", "0"]):
        ant = cli.parse(["--env", "ant", *argv])[0]
        assert not [n for n in train.start_notes(ant) if "preset steps its evals" in n], argv


# ------------------------------------------------------------------------------------- eval


def test_eval_only_reproduces_the_logged_evals(run_a, capsys):
    cfg, a = run_a
    recs = {r["env_steps"]: r for r in read_metrics(cfg.run_dir) if "eval_return" in r}
    assert sorted(recs) == [3 * CHUNK, 6 * CHUNK] == steps_on_disk(cfg.run_dir)
    for step, extra in ((6 * CHUNK, []), (3 * CHUNK, ["--checkpoint-step", str(3 * CHUNK)])):
        assert cli.main(["--restore", cfg.run_dir, "--eval-only", "--json", *extra]) == 0
        lines = capsys.readouterr().out.strip().splitlines()
        assert len(lines) == 1
        out = json.loads(lines[0])
        assert out["checkpoint_step"] == step and out["eval_episodes"] == cfg.eval_episodes
        for k in ("eval_return", "eval_return_std", "eval_return_min", "eval_length"):
            assert out[k] == recs[step][k], (step, k)
    assert a.last_eval["eval_return"] == recs[6 * CHUNK]["eval_return"]


# ------------------------------------------------------------------------------------- outputs


def test_run_dir_outputs(run_a):
    cfg, _ = run_a
    d = Path(cfg.run_dir)
    saved = json.loads((d / "config.json").read_text())
    # config.json records the physics that ran ('auto' resolved: the toy task is pure JAX).
    assert saved["version"] == __version__ and saved["physics"] == "jax"
    assert Config.from_dict(saved) == dataclasses.replace(cfg, physics="jax")
    recs = read_metrics(d)
    assert [r["env_steps"] for r in recs] == [CHUNK * i for i in range(1, 7)]
    with open(d / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [r["env_steps"] for r in recs]
    assert float(rows[-1]["eval_return"]) == pytest.approx(recs[-1]["eval_return"])
    assert rows[0]["eval_return"] == ""  # no eval after the first chunk
    events = list((d / "tb").glob("events.out.tfevents.*"))
    assert events and all(e.stat().st_size > 0 for e in events)
    assert (d / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------- NaN


def test_nan_physics_resets_one_env_and_leaves_the_others_alone(run_a):
    cfg, a = run_a
    chunk = Run(cfg, envs.make(cfg.env, episode_length=cfg.episode_length)).chunk  # donates
    clean = jax.tree.map(jnp.copy, a.state)
    bad = jax.tree.map(jnp.copy, a.state)
    bad = bad.replace(env=bad.env.replace(physics=bad.env.physics.at[0].set(jnp.nan)))
    col = int(a.state.buffer.ptr)  # the column the chunk's first step writes
    s_clean, m_clean = jax.device_get(chunk(clean))
    s_bad, m_bad = jax.device_get(chunk(bad))

    assert m_clean["nan_resets"] == 0 and m_bad["nan_resets"] == 1
    assert m_bad["finite"] == 1.0 and m_bad["learning_iters"] == 16
    for k in ("critic_loss", "actor_loss", "alpha_loss", "q_mean", "critic_grad_norm"):
        assert np.isfinite(m_bad[k]), k
    assert np.isfinite(s_bad.env.physics).all()  # env 0 was reset
    first = jax.tree.map(lambda x: x[:, col], s_bad.buffer.data)
    ref = jax.tree.map(lambda x: x[:, col], s_clean.buffer.data)
    # The poisoned env's transition is masked out (reward and next_obs zeroed) ...
    assert first.valid[0] == 0.0 and ref.valid[0] == 1.0
    assert first.reward[0] == 0.0 and not first.next_obs[0].any()
    np.testing.assert_array_equal(first.obs[0], ref.obs[0])
    np.testing.assert_array_equal(first.action[0], ref.action[0])
    # ... the other envs' transitions are those of the run without the NaN ...
    for name in ("obs", "action", "reward", "next_obs", "terminated", "valid"):
        np.testing.assert_array_equal(getattr(first, name)[1:], getattr(ref, name)[1:], name)
    # ... and it is the only invalid transition in the buffer.
    valid = s_bad.buffer.data.valid[:, : int(s_bad.buffer.size)]
    assert valid.sum() == valid.size - 1


# ------------------------------------------------------------------------------------- divergence


def test_divergence_raises_exits_3_and_keeps_the_last_checkpoint(run_a, tmp_path, capsys):
    """A replay buffer whose stored rewards are NaN (marked valid, so the mask cannot hide them)
    makes the first critic loss non-finite."""
    cfg_a, a = run_a
    d = tmp_path / "div"
    cfg = dataclasses.replace(cfg_a, run_dir=str(d), total_steps=9 * CHUNK, checkpoint_every=CHUNK)
    data = a.state.buffer.data
    poisoned = a.state.replace(
        buffer=a.state.buffer.replace(data=data.replace(reward=jnp.full_like(data.reward, jnp.nan)))
    )
    d.mkdir()
    (d / "config.json").write_text(json.dumps({**cfg.to_dict(), "version": __version__}))
    shutil.copy(Path(cfg_a.run_dir) / "metrics.jsonl", d / "metrics.jsonl")
    with Checkpointer(d) as ckpt:
        ckpt.save(6 * CHUNK, poisoned, config=cfg.to_dict())

    with pytest.raises(Diverged) as e:
        train.train(cfg, RunControl(restore=str(d)), quiet=True)
    msg = str(e.value)
    assert "\n" not in msg and "non-finite critic_loss" in msg, msg
    assert f"at env step {7 * CHUNK}" in msg, msg
    assert steps_on_disk(d) == [6 * CHUNK]  # nothing saved from the diverged chunk
    assert [r["env_steps"] for r in read_metrics(d)] == [CHUNK * i for i in range(1, 7)]

    # Through the CLI (the resume diverges again, in the same way): exit status 3, the message on
    # one line of stderr, and still no checkpoint from the bad state.
    capsys.readouterr()
    assert cli.main(["--restore", str(d)]) == cli.EXIT_DIVERGED == 3
    assert capsys.readouterr().err == f"error: {msg}\n"
    assert steps_on_disk(d) == [6 * CHUNK]


# ------------------------------------------------------------------------------------- signals


def start_run(cwd: Path, jax_cache: Path, **kw) -> subprocess.Popen:
    """`run.py` on the point config in `cwd`, run dir `run` (relative), for ~1000 chunks."""
    cfg = pcfg("run", total_steps=1000 * CHUNK, eval_every=0, **kw)
    log = open(cwd / "run.log", "w")  # a file, not a pipe that could fill up and block the run
    return subprocess.Popen(
        [sys.executable, str(REPO / "run.py"), *flags(cfg)],
        cwd=cwd,
        env=subprocess_env(jax_cache),
        stdout=log,
        stderr=subprocess.STDOUT,
    )


def wait_for(cond, proc: subprocess.Popen, cwd: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            pytest.fail(
                f"run ended or stalled (rc {proc.returncode}):\n{(cwd / 'run.log').read_text()}"
            )
        time.sleep(0.002)


def test_kill_9_mid_save_resumes_from_the_last_complete_checkpoint(
    tmp_path, jax_cache, monkeypatch, capsys
):
    proc = start_run(tmp_path, jax_cache, checkpoint_every=CHUNK)  # a save after every chunk
    ckpts = tmp_path / "run" / "checkpoints"

    def mid_save() -> bool:
        names = os.listdir(ckpts) if ckpts.is_dir() else []
        return any(n.isdigit() for n in names) and any(TMP_SUFFIX in n for n in names)

    wait_for(mid_save, proc, tmp_path)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    last = steps_on_disk(tmp_path / "run")[-1]
    # Whether or not the kill left the in-flight save's tmp dir, plant a complete-looking one of a
    # later step: a tmp dir is never a checkpoint.
    shutil.copytree(ckpts / str(last), ckpts / f"{last + 100 * CHUNK}{TMP_SUFFIX}")

    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert cli.main(["--restore", "run", "--total-steps", str(last + 2 * CHUNK)]) == 0
    out = capsys.readouterr().out
    assert f"resumed at step {last} " in out, out
    assert "set up in " in out and "compiling the training program (train_chunk) ..." in out, out
    assert steps_on_disk("run")[-1] == last + 2 * CHUNK
    assert not [n for n in os.listdir(ckpts) if TMP_SUFFIX in n]  # stale tmp dirs removed
    # Records the killed run logged past its last checkpoint were dropped: one per chunk.
    recs = read_metrics("run")
    assert [r["env_steps"] for r in recs] == list(range(CHUNK, last + 2 * CHUNK + 1, CHUNK))
    assert "eval_return" in recs[-1]
    evals = [r for r in recs if r["env_steps"] > last and "eval_return" in r]  # since the resume
    best = max(evals, key=lambda r: r["eval_return"])
    assert f"best eval {best['eval_return']:,.1f} at env step {best['env_steps']:,} " in out, out


def test_sigterm_saves_exits_0_and_a_resume_without_the_buffer_refills_it(
    tmp_path, jax_cache, monkeypatch
):
    """SIGTERM: the chunk finishes, is logged and saved, exit 0. The run does not save its buffer
    (--no-checkpoint-buffer): the resume starts from an empty one and refills it first."""
    proc = start_run(tmp_path, jax_cache, checkpoint_every=0, checkpoint_buffer=False)
    run = tmp_path / "run"
    metrics = run / "metrics.jsonl"
    wait_for(
        lambda: metrics.is_file() and len(metrics.read_text().splitlines()) >= 2, proc, tmp_path
    )
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0, (tmp_path / "run.log").read_text()
    recs = read_metrics(run)
    last = recs[-1]["env_steps"]
    assert [r["env_steps"] for r in recs] == list(range(CHUNK, last + 1, CHUNK))
    assert steps_on_disk(run) == [last]  # --checkpoint-every 0: saved only on the signal
    assert f"stopped at env step {last};" in (tmp_path / "run.log").read_text()

    cfg = Config.from_dict(json.loads((run / "config.json").read_text()))
    assert cfg == pcfg("run", total_steps=1000 * CHUNK, eval_every=0, checkpoint_every=0,
                       checkpoint_buffer=False, physics="jax")  # fmt: skip
    r = Run(cfg, envs.make(cfg.env, episode_length=cfg.episode_length))
    abstract = jax.eval_shape(r.init, jax.random.PRNGKey(0))
    with Checkpointer(run, create=False) as ckpt:
        assert ckpt.read_metadata()["buffer_saved"] is False
        restored = ckpt.restore(abstract)
    assert int(restored.env_steps) == last
    assert int(restored.buffer.size) == 0 and int(restored.buffer.ptr) == 0
    assert all(not np.asarray(x).any() for x in jax.tree.leaves(restored.buffer.data))

    monkeypatch.chdir(tmp_path)
    c = train.train(
        dataclasses.replace(cfg, total_steps=last + CHUNK), RunControl(restore="run"), quiet=True
    )
    assert [r["env_steps"] for r in read_metrics("run")] == list(
        range(CHUNK, last + CHUNK + 1, CHUNK)
    )
    assert steps_on_disk("run") == [last, last + CHUNK]
    assert int(c.state.env_steps) == last + CHUNK
    assert int(c.state.buffer.size) == 16  # only the chunk after the resume
    # Learning ran from iteration 15 (learning_starts 64 = 16 iterations) to the stop after
    # iteration L - 1. After the resume (iteration L) it waits until the empty buffer holds 16
    # steps again: only the chunk's last iteration, L + 15, learns.
    iters = last // cfg.num_envs
    assert int(c.state.learner.num_updates) == cfg.updates_per_step * ((iters - 15) + 1)
    assert math.isfinite(c.records[-1]["critic_loss"]) and math.isfinite(c.last_eval["eval_return"])


# ---------------------------------------------------------------------------- --compile-only


def test_compile_only_fills_the_cache_and_a_run_of_that_config_loads_it(
    tmp_path, private_jax_cache, capsys
):
    jax_cache = private_jax_cache

    names = ("jit_train_chunk", "jit_run", "jit_init")

    def programs() -> set[str]:  # cache entries of the programs a run compiles
        return {p.name for p in jax_cache.iterdir() if p.name.startswith(names)}

    # the smallest programs (a Gaussian actor, a mean critic), compiled into the private cache,
    # each kept however briefly it compiled (JAX's default skips programs under 1 s)
    cfg = pcfg(tmp_path / "run", actor="gaussian", critic="mean")
    before = programs()
    min_s = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    try:
        times = commands.compile_only(cfg)
        filled = programs() - before
        assert sorted(n.split("-")[0] for n in filled) == ["jit_init", "jit_run", "jit_train_chunk"]
        assert set(times) == {"train_chunk_s", "eval_s", "init_s"}
        assert not (tmp_path / "run").exists()
        train.train(cfg, quiet=True)  # the same config: all three programs come from the cache
        assert programs() == before | filled
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_s)
    # and from the command line: one line that says what was compiled, and where to
    assert cli.main([*flags(cfg), "--compile-only"]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("compiled train_chunk in ") and ", eval in " in out, out
    assert ", init in " in out, out
    assert out.endswith(f", into {jax_cache}") and programs() == before | filled


def test_compile_only_with_eval_beside_compiles_the_program_that_starts_an_eval(
    tmp_path, private_jax_cache
):
    """--eval-beside's fourth program (`start_eval`, compiled as init is) goes into the cache
    with the others, and a run of that config compiles nothing."""
    cfg = pcfg(tmp_path / "run", actor="gaussian", critic="mean", eval_beside=True,
               checkpoint_every=0, total_steps=8 * CHUNK)  # fmt: skip
    names = ("jit_train_chunk", "jit_run", "jit_init", "jit_start_eval")
    programs = lambda: {p.name for p in private_jax_cache.iterdir() if p.name.startswith(names)}
    min_s = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    try:
        times = commands.compile_only(cfg)
        filled = programs()
        assert set(times) == {"train_chunk_s", "eval_s", "start_eval_s", "init_s"}
        assert sorted(n.split("-")[0] for n in filled) == sorted(names)
        r = train.train(cfg, quiet=True)  # the same config: its four programs from the cache
        assert programs() == filled
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_s)
    assert [x["env_steps"] for x in r.records if "eval_return" in x] == [
        3 * CHUNK,
        6 * CHUNK,
        8 * CHUNK,
    ]


def test_a_fresh_start_compiles_train_chunk_while_init_runs(tmp_path, monkeypatch):
    """train_chunk compiles on its thread while init runs (init here waits until that compile
    has begun), from the state's shapes and layout: the very program a state from init gives."""
    s = setup(pcfg(tmp_path / "run"))
    lengths = chunk_lengths(s.cfg, 0)[:1]
    begun = threading.Event()
    real_compile, real_init = compiling.compile_chunks, Setup.init_state

    def compile_chunks(*args):
        begun.set()
        return real_compile(*args)

    def init_state(self):
        assert begun.wait(120), "init ran before train_chunk's compile began"
        return real_init(self)

    monkeypatch.setattr(compiling, "compile_chunks", compile_chunks)
    monkeypatch.setattr(Setup, "init_state", init_state)
    said: list[str] = []
    state, fns, compile_s = compiling.start_fresh(s, lengths, said.append)
    assert list(fns) == lengths and compile_s > 0
    assert [m for m in said if m.startswith("initialised the state in ")], said
    monkeypatch.undo()
    serial = s.init_state()
    assert_trees_equal(state, serial)
    n, chunk = lengths[0], s.programs.train_chunk
    assert (
        chunk.lower(s.programs.abstract_state, s.hyper, n).as_text()
        == chunk.lower(serial, s.hyper, n).as_text()
    )
    state, metrics = fns[n](state, s.hyper)
    assert int(np.max(state.env_steps)) == n * s.cfg.num_envs and float(metrics["finite"]) == 1.0


@pytest.mark.parametrize("num_seeds", [1, 2])
def test_a_run_traces_init_once(tmp_path, num_seeds):
    """The state's layout (build), its shapes for train_chunk's compile (`abstract_state`) and
    init's own program (`init_args`) come from one trace of init: its env reset runs once."""
    s = setup(pcfg(tmp_path / "run", num_seeds=num_seeds))
    env = CountingEnv(s.env)
    s = dataclasses.replace(s, env=env, programs=loop.build(s.cfg, env))
    assert env.resets == 1
    abstract = s.programs.abstract_state
    lowered = s.programs.init.lower(*s.init_args())
    assert env.resets == 1
    assert jax.tree.map(lambda x: (x.shape, x.dtype), abstract) == jax.tree.map(
        lambda x: (x.shape, x.dtype), lowered.out_info
    )


def test_an_error_in_init_is_raised_without_waiting_for_the_compile(tmp_path, monkeypatch):
    cfg = pcfg(tmp_path / "run", actor="gaussian", critic="mean")
    s = setup(cfg)
    release, begun, ended = threading.Event(), threading.Event(), threading.Event()

    def compile_chunks(*args):  # a compile that lasts until the test lets it end
        begun.set()
        release.wait(60)
        ended.set()
        return {}, 0.0

    def init_state(self):
        begun.wait(120)
        raise RuntimeError("out of memory in init")

    monkeypatch.setattr(compiling, "compile_chunks", compile_chunks)
    monkeypatch.setattr(Setup, "init_state", init_state)
    try:
        with pytest.raises(RuntimeError, match="out of memory in init"):
            compiling.start_fresh(s, chunk_lengths(s.cfg, 0)[:1], lambda msg: None)
        assert not ended.is_set()  # raised while the compile still ran
    finally:
        release.set()
