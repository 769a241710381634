"""Train: set up, compile, then run compiled chunks; between them log, evaluate, checkpoint."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

from fpdrl_mjx import __version__, parallel, rundir
from fpdrl_mjx.checkpoint import Checkpointer
from fpdrl_mjx.compiling import EvalPrograms, compile_chunks, start_fresh
from fpdrl_mjx.config import Config, ConfigError, RunControl
from fpdrl_mjx.eval_queue import EvalQueue
from fpdrl_mjx.metrics import MetricsWriter
from fpdrl_mjx.presets import preset_for
from fpdrl_mjx.progress import Progress, log_line
from fpdrl_mjx.records import (
    check_finite,
    chunk_records,
    entropy_gap_note,
    eval_summary,
    peak_memory_gb,
    progress_info,
)
from fpdrl_mjx.schedule import Schedule, StopFlag
from fpdrl_mjx.setup import (
    Setup,
    auto_warp_note,
    chunk_lengths,
    describe_devices,
    eval_key,
    make_eval_fn,
    mean_of,
    per_member,
    setup,
)
from fpdrl_mjx.validate import beside_obstacle

# What a late eval adds to the console line (its chunk's training numbers were shown at once).
EVAL_PROGRESS_KEYS = ("eval_return", "variants", "eval_best", "eval_worst")


@dataclass
class Result:
    """What a finished run hands back (for tests, benchmarks and the CLI)."""

    state: Any
    run_dir: Path
    records: list[dict[str, Any]] = field(default_factory=list)
    compile_s: float = 0.0
    last_eval: dict[str, float] | None = None
    interrupted: bool = False


def train(
    cfg: Config,
    control: RunControl | None = None,
    *,
    quiet: bool = False,
    stop_after_chunks: int | None = None,
) -> Result:
    """Train according to `cfg` (resuming `control.restore` if set); returns the final state.

    `stop_after_chunks` stops (with a checkpoint) after that many chunks of this call, as a
    signal would: used by the resume tests.
    """
    control = control or RunControl()
    t0 = time.perf_counter()  # the run's clock: its setup (the programs' tracing) counts
    s = setup(cfg, control)
    with auto_warp_note(s.auto_warp):
        return _train(s, control, quiet, stop_after_chunks, t0)


def _train(s: Setup, control: RunControl, quiet: bool, stop_after: int | None, t0: float) -> Result:
    cfg = s.cfg
    primary = jax.process_index() == 0  # of several hosts, one logs; all take part in the rest
    verbose = primary and not quiet
    say = log_line if verbose else (lambda msg: None)
    resuming = control.restore is not None
    # Absolute: Orbax refuses relative checkpoint paths (the default runs/... is relative).
    run_dir = Path(control.restore if resuming else (cfg.run_dir or rundir.default_run_dir(cfg)))
    run_dir = run_dir.absolute()
    if resuming:  # refused before anything in the run dir changes
        with Checkpointer(run_dir, create=False) as reader:
            check_resumable(cfg, control, reader.latest_step())
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        if primary:
            rundir.write_config(run_dir, cfg.to_dict(), __version__)
    except OSError as e:
        raise ConfigError(f"--run-dir: cannot write to {run_dir} ({e.strerror})") from None
    say(describe_devices(parallel.resolve_num_devices(cfg.num_devices)))
    for note in start_notes(cfg):
        say(note)

    ckpt = Checkpointer(run_dir, keep=cfg.keep_checkpoints, save_buffer=cfg.checkpoint_buffer)
    setup_s = time.perf_counter() - t0  # config, env, the programs traced; before init/restore
    say(f"set up in {setup_s:.1f} s (the config checked, the env built, the programs traced)")
    try:
        if resuming:
            state = ckpt.restore(s.programs.abstract_state, control.checkpoint_step)
            start = int(np.max(state.env_steps))
            lengths = chunk_lengths(cfg, start // cfg.num_envs)
            chunk_fns, compile_s = compile_chunks(s, state, lengths[:1], say)
        else:
            start, lengths = 0, chunk_lengths(cfg, 0)
            state, chunk_fns, compile_s = start_fresh(s, lengths[:1], say)
    except BaseException:
        ckpt.close()  # else Orbax's threads outlive the failed start
        raise
    # The writer opens first: its imports would stall behind the eval program's tracing.
    writer = MetricsWriter(run_dir, resume=resuming, resume_step=start) if primary else None
    # The eval programs compile while the first chunks run.
    eval_programs = EvalPrograms(s, state, say) if cfg.eval_episodes > 0 else None
    eval_fn = make_eval_fn(s) if eval_programs is None else eval_programs.eval

    result = Result(state=None, run_dir=run_dir, compile_s=compile_s)
    schedule = Schedule.starting_at(cfg, start, t0, control.max_minutes)
    progress = Progress(
        cfg.total_iters() * cfg.num_envs,
        start_steps=start,
        enabled=verbose,
        time_limit_s=None if schedule.deadline is None else schedule.deadline - time.perf_counter(),
    )
    say(
        f"{cfg.env} ({cfg.physics} physics): obs {s.env.obs_size}, act {s.env.action_size} | "
        f"{cfg.algo}: {cfg.actor} actor + {cfg.critic} critic | {cfg.num_envs} envs x "
        f"{cfg.iters_per_chunk()} steps a chunk | "
        + (f"resumed at step {start} | " if resuming else "")
        + f"run dir {run_dir}"
    )
    # wall_time_s counts from the start of setup (what a user waits for after the imports, as
    # Brax's progress times count from its train() on); a resumed run continues its clock.
    pending = ckpt.read_metadata(start).get("pending_evals", []) if resuming else []
    written = rundir.written_steps(run_dir, start) if resuming else set()
    held_wall = [r["wall_time_s"] for p in pending for r in p["records"]]
    wall0 = t0 - (max([rundir.last_wall_time(run_dir, start), *held_wall]) if resuming else 0.0)
    iters_done = start // cfg.num_envs
    env_steps, chunks_done, gap_noted, held_noted = start, 0, False, False
    start_s: float | None = None
    # Only an estimated log pi (the flow's trace modes) can part from the true one.
    traced_logp = s.programs.actor.has_density and not s.programs.actor.exact_log_prob
    evals = EvalQueue(cfg, eval_fn, clock=lambda: time.perf_counter() - wall0)
    evals.resume(pending, written)  # the resumed checkpoint's evals still stepping beside

    def shown_of(records: list[dict[str, Any]]) -> dict[str, Any]:  # the members' mean
        return records[0] if len(records) == 1 else mean_of(records)

    def log(records: list[dict[str, Any]]) -> None:
        nonlocal gap_noted
        for record in records:
            result.records.append(record)
            if writer is not None:
                writer.write(record)
        evs = evals.last_eval
        if evs is not None:
            result.last_eval = evs[0] if len(evs) == 1 else mean_of(evs)
        shown = shown_of(records)
        # The chunk's own numbers went to the console at its end; an eval may come later.
        info = progress_info(cfg, shown, records)
        progress.note({k: info[k] for k in EVAL_PROGRESS_KEYS if k in info})
        note = entropy_gap_note(shown) if traced_logp and not gap_noted else None
        if note is not None:  # once a run: the per-chunk numbers are in metrics.jsonl
            progress.log_line(note)
            gap_noted = True

    try:
        with StopFlag() as stop:
            while not schedule.finished(iters_done):
                n = schedule.chunk_iters(iters_done)
                if n not in chunk_fns:  # the last chunk, shorter: its own program
                    chunk_fns.update(compile_chunks(s, state, [n], say)[0])
                t = time.perf_counter()
                if start_s is None:  # setup, init/restore, compile and the rest of the start
                    start_s = t - t0
                state, metrics = chunk_fns[n](state, s.hyper)
                ms = per_member(cfg, metrics)  # the one host sync of a chunk
                dt = time.perf_counter() - t
                iters_done += n
                env_steps = int(np.max(state.env_steps))
                chunks_done += 1
                check_finite(cfg, ms, env_steps)
                records = chunk_records(cfg, ms, env_steps, n, dt, time.perf_counter() - wall0)
                for record in records:
                    record["compile_s"] = compile_s  # of this process's train_chunk
                    record["start_s"] = start_s  # its start, to the first chunk's dispatch
                    record["setup_s"] = setup_s
                last = schedule.finished(iters_done) or schedule.out_of_time()
                stopping = stop.signal is not None or chunks_done == stop_after
                save = schedule.checkpoint_due(env_steps, last or stopping)
                ends = last or stopping
                if schedule.eval_due(env_steps, last):
                    key = eval_key(cfg, env_steps)
                    evals.read_done(state, iters_done)  # a slot just done is free again
                    slot = None if ends else evals.free_slot()
                    if slot is None:
                        evals.add(records, state, key)
                    else:  # its episodes step with the next chunks
                        state = eval_programs.start(state, np.int32(slot), key)
                        evals.add_beside(records, slot, key, iters_done + s.env.episode_length)
                else:
                    evals.add(records)
                # Every record goes out now, its eval run, at the end; at a checkpoint too, but
                # where only evals beside training are held (the checkpoint keeps those).
                flush = ends or (save and not evals.holds_only_beside())
                for done in evals.take(flush, state=state, iters_done=iters_done):
                    log(done)
                if evals.waiting_for_program() and not held_noted:
                    progress.log_line(
                        f"the eval at env step {env_steps} runs once its program has compiled; "
                        "training goes on"
                    )
                    held_noted = True
                # Training's numbers at once, whether or not the chunk's records wait for an eval.
                progress.update(env_steps, progress_info(cfg, shown_of(records), records))
                if save:
                    held = {"pending_evals": evals.pending()}
                    ckpt.save(env_steps, state, config=cfg.to_dict(), metadata=held)
                if stopping or (last and not schedule.finished(iters_done)):
                    result.interrupted = True
                    break
        ckpt.wait()
    except BaseException:
        for done in evals.take(run=False):  # a failed run's held records, without their evals
            log(done)
        raise
    finally:
        progress.close()
        if writer is not None:
            writer.close()
        ckpt.close()
        if eval_programs is not None:
            eval_programs.close()
    if (summary := eval_summary(result.records)) is not None:
        say(summary)
    if result.interrupted:
        say(f"stopped at env step {env_steps}; resume with: python run.py --restore {run_dir}")
    mem = peak_memory_gb()
    if mem is not None:
        say(f"peak device memory {mem:.2f} GiB")
    if primary and any("eval_return" in r for r in result.records):
        from fpdrl_mjx.plot import plot_runs

        plot_runs([run_dir], run_dir / rundir.CURVES_PNG)
    result.state = state
    return result


def check_resumable(cfg: Config, control: RunControl, latest: int | None) -> None:
    """A training resume continues from the newest checkpoint and needs steps left to take."""
    step = control.checkpoint_step
    if step is not None and latest is not None and step != latest:
        raise ConfigError(
            f"--checkpoint-step: training continues from the newest checkpoint ({latest}), not "
            f"{step} (its later checkpoints would be overwritten); --eval-only evaluates {step}"
        )
    if latest is not None and latest >= cfg.total_iters() * cfg.num_envs:
        raise ConfigError(
            f"--total-steps: the run already has {latest} env steps of its {cfg.total_steps}; "
            "give a larger --total-steps to train on"
        )


def start_notes(cfg: Config) -> list[str]:
    """What a user should know before the first chunk: a GPU-sized run on a CPU; a preset's
    evals beside training that this run cannot take; eval and checkpoint intervals that only
    chunk ends can honour."""
    notes = []
    if jax.default_backend() == "cpu" and cfg.num_envs > 256:
        notes.append(
            f"warning: --num-envs {cfg.num_envs} on a CPU is a GPU-sized run (minutes per "
            "chunk); for a CPU smoke run try --preset smoke; for CUDA: pip install -e '.[cuda]'"
        )
    slots = cfg.eval_slots()
    dropped = cfg.has_evals() and not cfg.eval_beside
    obstacle = beside_obstacle(cfg, len(jax.devices())) if dropped else None
    if obstacle and preset_for(cfg.env, cfg.preset).get("eval_beside"):
        notes.append(
            f"note: the {cfg.preset or cfg.env} preset steps its evals beside training, but "
            f"{obstacle}: they run in their own program, training waiting for each"
        )
    if slots:
        notes.append(
            f"note: --eval-beside steps {slots} x {cfg.eval_episodes} eval envs beside the "
            f"{cfg.num_envs} training envs (up to {slots} evals at once)"
        )
    chunk = cfg.steps_per_chunk()
    for name in ("eval_every", "checkpoint_every"):
        every = getattr(cfg, name)
        if 0 < every < chunk:
            notes.append(
                f"note: --{name.replace('_', '-')} {every} is below one chunk ({chunk} env "
                "steps, --log-every): it happens at every chunk's end"
            )
    return notes
