"""Where the whole training loop's time goes, part by part: a profile of one compiled chunk.

Builds the trainer's own `train_chunk` (the run `bench.throughput` times: batch, updates per
vectorised step, network widths), runs one chunk of random acting and one of learning, then
records a third under `jax.profiler`. Every kernel (GPU) or thunk (CPU) in the trace names the
HLO instruction it ran; the compiled module's metadata gives that instruction's JAX name stack,
and the named scopes of `fpdrl_mjx/loop.py` (act, env_step, replay_insert, replay_sample,
critic_target, critic_update, actor_update, alpha_update, target_ema) sort the time. Prints, per
variant, milliseconds per vectorised env step in each part, its share of all kernel time,
kernels launched, and how busy the device was (kernel time / wall time; on a CPU, thunks of
several threads overlap, so it can pass 1). "other" is JAX code outside those scopes (keys,
metrics); "actor_update/velocity" is the flow's velocity field (and its JVPs) inside the actor's
update, "actor_update/slogdet" the exact density's log-determinants there (SUBSCOPES); "(no
metadata)" what XLA added itself (copies of loop carries), "(not in the module)" events naming
no instruction of the module (their names are listed: the top ones by time).

On a GPU, XLA runs a loop body's kernels as CUDA graphs (command buffers), and the profiler then
names the graph, not the instructions (98% of the events on an H100). The script turns
command buffers off (`--xla_gpu_enable_command_buffer=`) unless `--keep-command-buffers`: each
kernel is then launched alone, so the parts are exact while the wall time is that of a program
without graphs (compare it with a `--keep-command-buffers` run, or `bench.throughput`).

`--preset` profiles the env's own preset instead, the program `python run.py --env ENV
--num-envs N` trains (variant sac: with `--algo sac`): its batch, updates, networks and flow
settings, its diagnostics; evals and saves off.

    python -m bench.profile_loop --env ant --num-envs 2048 --variants fpdrl sac --out $OUT/pl.json
    python -m bench.profile_loop --env ant --num-envs 2048 --preset --iters-per-chunk 8 \\
        --variants fpdrl sac --out $OUT/pl_preset.json
    python -m bench.profile_loop --env inverted_pendulum --num-envs 8 --batch-size 64 \\
        --iters-per-chunk 16 --variants sac  # CPU
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time
from pathlib import Path

from bench.throughput import bench_config, bench_schedule

SCOPES = ("act", "env_step", "replay_insert", "replay_sample", "critic_target", "critic_update",
          "actor_update", "alpha_update", "target_ema")  # fmt: skip
# The flow's own scopes (networks/flow.py, networks/euler.py): its velocity field (with its JVPs)
# and the exact density's log-determinants, counted apart inside each of SCOPES.
SUBSCOPES = ("velocity", "slogdet")
VARIANTS = {"fpdrl": ("flow", "quantile"), "sac": ("gaussian", "mean")}
BENCH = {"batch_size": 8192, "updates": 8, "buffer_size": 1 << 20}  # without --preset
# `%name = type opcode(...), ..., metadata={op_name="jit(train_chunk)/while/body/..." ...}`
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_OPCODE = re.compile(r"\s([a-z][\w\-]*)\(")
_OP_NAME = re.compile(r'metadata=\{[^}]*?op_name="([^"]*)"')
# Instructions whose trace events enclose those of the instructions they run (on a CPU, a
# while thunk spans its body's thunks): counting them too would count that time twice.
CONTAINERS = ("while", "conditional", "call", "async-start", "async-done")
NO_METADATA = "(no metadata)"  # instructions XLA added (copies of loop carries, ...)
NOT_IN_MODULE = "(not in the module)"  # events naming no instruction (e.g. a CUDA graph)


def scope_of(op_name: str) -> str:
    """The innermost of our named scopes in a JAX name stack ('other' if none), and within it
    the innermost of the flow's (SUBSCOPES) as 'actor_update/slogdet': the stack's parts are
    split on '/' and unwrapped from transformations such as transpose(jvp(...))."""
    found, sub = "other", None
    for part in op_name.split("/"):
        for name in re.split(r"[()]", part):
            if name in SCOPES:
                found, sub = name, None
            elif name in SUBSCOPES:
                sub = name
    return f"{found}/{sub}" if sub else found


def instruction_scopes(hlo_text: str) -> dict[str, str | None]:
    """HLO instruction name -> our scope (None for a control-flow container), from a compiled
    module's text."""
    out: dict[str, str | None] = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if not m:
            continue
        op = _OPCODE.search(" " + m.group(2))
        if op and op.group(1) in CONTAINERS:
            out[m.group(1)] = None
            continue
        name = _OP_NAME.search(m.group(2))
        out[m.group(1)] = scope_of(name.group(1)) if name else NO_METADATA
    return out


def trace_events(trace_dir: str) -> list[dict]:
    """All events of the perfetto trace that `jax.profiler.trace` wrote under trace_dir."""
    files = glob.glob(os.path.join(trace_dir, "**", "*perfetto_trace.json.gz"), recursive=True)
    if not files:
        return []
    with gzip.open(files[0], "rt") as f:
        trace = json.load(f)
    return trace["traceEvents"] if isinstance(trace, dict) else trace


def device_events(trace_dir: str) -> list[dict]:
    """The trace's complete events that ran an HLO instruction (args.hlo_op), device kernels
    on a GPU and XLA's thunks on a CPU."""
    return [e for e in trace_events(trace_dir)
            if e.get("ph") == "X" and (e.get("args") or {}).get("hlo_op")]  # fmt: skip


def preset_config(a: argparse.Namespace, variant: str):
    """What `python run.py --env ENV --num-envs N` trains (variant sac: `--algo sac`), with
    --batch-size / --updates / --buffer-size where given; one chunk of random acting
    (learning_starts), then two of learning; no evals, no saves."""
    import dataclasses

    from fpdrl_mjx.cli import parse

    argv = ["--env", a.env, "--num-envs", str(a.num_envs)]
    argv += ["--algo", "sac"] if variant == "sac" else []
    for name, value in (("--batch-size", a.batch_size), ("--updates-per-step", a.updates),
                        ("--buffer-size", a.buffer_size)):  # fmt: skip
        argv += [name, str(value)] if value is not None else []
    cfg, _ = parse(argv)
    if (cfg.actor, cfg.critic) != VARIANTS[variant]:
        raise ValueError(f"{variant}: the preset trains {cfg.actor} + {cfg.critic}")
    return dataclasses.replace(cfg, **bench_schedule(a.num_envs, a.iters_per_chunk, chunks=2))


def profile(a: argparse.Namespace, variant: str) -> dict:
    import jax

    from fpdrl_mjx.setup import setup  # checks the config (config.validate)

    cfg = preset_config(a, variant) if a.preset else bench_config(a, *VARIANTS[variant], chunks=2)
    s = setup(cfg)
    cfg, state = s.cfg, s.init_state()
    t = time.perf_counter()
    compiled = s.programs.train_chunk.lower(state, s.hyper, cfg.iters_per_chunk()).compile()
    compile_s = time.perf_counter() - t
    scopes = instruction_scopes(compiled.as_text())
    for _ in range(2):  # random acting (learning_starts), then the first learning chunk
        state, _ = jax.block_until_ready(compiled(state, s.hyper))
    with tempfile.TemporaryDirectory() as tdir:
        with jax.profiler.trace(tdir, create_perfetto_trace=True):
            t = time.perf_counter()
            state, _ = jax.block_until_ready(compiled(state, s.hyper))
            wall = time.perf_counter() - t
        events = device_events(tdir)
    iters = cfg.iters_per_chunk()
    per: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
    unknown: collections.Counter[str] = collections.Counter()  # its time (us) by name
    for e in events:
        op, dur = e["args"]["hlo_op"], float(e.get("dur", 0.0))  # microseconds
        if op not in scopes:
            unknown[op] += dur
        part = scopes.get(op, NOT_IN_MODULE)
        if part is None:
            continue
        rec = per[part]
        rec[0] += 1
        rec[1] += dur
    busy_us = sum(v[1] for v in per.values())
    return {
        "variant": variant, "actor": cfg.actor, "critic": cfg.critic, "physics": cfg.physics,
        "num_envs": cfg.num_envs, "batch_size": cfg.batch_size, "updates": cfg.updates_per_step,
        "compile_s": compile_s, "wall_ms_per_iter": 1000 * wall / iters,
        "env_steps_per_s": cfg.num_envs * iters / wall,
        "kernel_ms_per_iter": busy_us / 1000 / iters, "busy_fraction": busy_us / 1e6 / wall,
        "command_buffers": a.keep_command_buffers, "events": len(events),
        "events_not_in_module": sum(1 for e in events if e["args"]["hlo_op"] not in scopes),
        "not_in_module_top": {k: v / 1000 / iters for k, v in unknown.most_common(8)},
        "parts": {k: {"ms_per_iter": v[1] / 1000 / iters, "share": v[1] / max(busy_us, 1e-9),
                      "events_per_iter": v[0] / iters}
                  for k, v in sorted(per.items(), key=lambda kv: -kv[1][1])},
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--batch-size", type=int, default=None, help="default 8192 (--preset: its)")
    p.add_argument("--updates", type=int, default=None,
                   help="gradient updates per env step; default 8 (--preset: its)")  # fmt: skip
    p.add_argument("--iters-per-chunk", type=int, default=32, help="vectorised steps a chunk")
    p.add_argument("--buffer-size", type=int, default=None, help="default 2^20 (--preset: its)")
    p.add_argument("--preset", action="store_true",
                   help="the env's own preset as run.py trains it (sac: --algo sac)")  # fmt: skip
    p.add_argument("--variants", nargs="+", default=["fpdrl", "sac"], choices=sorted(VARIANTS))
    p.add_argument("--out", type=Path, default=Path("profile_loop.json"))
    p.add_argument("--keep-command-buffers", action="store_true",
                   help="leave XLA's CUDA graphs on (the trainer's own program; the profiler "
                        "then cannot name their kernels' instructions)")  # fmt: skip
    a = p.parse_args()
    if not a.preset:  # the preset brings its own
        for k, default in BENCH.items():
            if getattr(a, k) is None:
                setattr(a, k, default)
    if not a.keep_command_buffers:  # before jax starts its backend
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_gpu_enable_command_buffer=".strip()
    import jax

    res = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "rows": []}
    for v in a.variants:
        try:
            row = profile(a, v)
        except Exception as e:  # one failed variant must not lose the others
            row = {"variant": v, "error": repr(e)[-300:]}
        res["rows"].append(row)
        a.out.write_text(json.dumps(res, indent=1))
    print(f"\ndevice {res['device']}, jax {res['jax']}, {a.env}, {a.num_envs} envs"
          f"{', the preset' if a.preset else ''}; ms per env step")  # fmt: skip
    for r in res["rows"]:
        if "error" in r:
            print(f"{r['variant']}: ERROR {r['error'][-80:]}")
            continue
        print(f"{r['variant']} ({r['actor']} + {r['critic']}, {r['physics']} physics, batch "
              f"{r['batch_size']}, {r['updates']} updates per env step): wall "
              f"{r['wall_ms_per_iter']:.2f} ms, kernels {r['kernel_ms_per_iter']:.2f} ms (busy "
              f"{r['busy_fraction']:.2f}), {r['env_steps_per_s']:,.0f} env-steps/s, compile "
              f"{r['compile_s']:.0f} s, command buffers {'on' if r['command_buffers'] else 'off'}, "
              f"{r['events_not_in_module']} of {r['events']} events not in the module")  # fmt: skip
        for k, v in r["parts"].items():
            print(f"  {k:14} {v['ms_per_iter']:8.3f} ms  {100 * v['share']:5.1f}%  "
                  f"{v['events_per_iter']:6.1f} kernels")  # fmt: skip
        for k, ms in r["not_in_module_top"].items():
            print(f"    not in the module: {k} {ms:.3f} ms")


if __name__ == "__main__":
    main()
