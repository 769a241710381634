"""An eval's cost in its own program, against its envs stepped beside training's in one batch.

A run's eval (`evaluate.py`) steps E envs for the episode length in a program of its own, the
chunks waiting meanwhile; on a GPU a physics step at E envs is mostly launch latency, so an
eval of 128 episodes costs about what 1,000 training env steps do. `--eval-beside` (`beside.py`)
steps the eval envs in the training's own env step instead: the eval rows' states joined to the
N training envs', N + S x E rows stepped at once, split again; each of S slots acts with the
policy's mode on a frozen copy of the actor (an eval every `eval_every` env steps, one episode
of `episode_length` steps each: S = ceil(episode_length / iterations between evals)). This
times its step, and checks its eval against the program's.

For the config `run.py` makes of the flags after `--` (the env's preset by default), it times

  eval     the run's eval program (`setup.make_eval_fn`), one call: E episodes
  train    `--steps` vectorised steps of the N training envs, acting with the policy's samples
  beside   the same steps with S x E eval rows joined, acting with the S frozen copies' modes

and prints what an eval costs each way: the program's seconds, against the extra ms a step
(beside - train) times the steps between two evals; and whether an eval's episodes stepped
beside training (its reset key, the program's policy) return what the program does. Also the
eval program compiled as init is, without XLA's GPU autotuning (beside training, its autotuned
compile took 82 s on an H100, 3-4x its time on an idle card): its compile seconds and its
speed. Each piece is printed and written to `--out` as it is measured, the question first.
Run, not asserted; on the GPU:

    python -m bench.eval_beside --out $OUT/eval_beside.json -- --env ant
    python -m bench.eval_beside --steps 20 -- --env inverted_pendulum --preset smoke   # CPU
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from bench._timing import median_s


def measure(run_flags: list[str], steps: int, repeats: int) -> Iterator[dict]:
    """The row's pieces, each as soon as it is measured."""
    import jax

    from fpdrl_mjx import beside, cli
    from fpdrl_mjx.setup import INIT_COMPILER_OPTIONS, eval_key, make_eval_fn, setup

    s = setup(*cli.parse(run_flags))
    cfg, env, pr = s.cfg, s.env, s.programs
    if cfg.num_members() != 1 or cfg.eval_episodes < 1 or cfg.eval_every < 1:
        raise SystemExit("eval_beside: one member (no --num-seeds / --sweep), and evals")
    if not cfg.eval_deterministic:  # the comparison steps the eval rows with the policy's mode
        raise SystemExit("eval_beside: a deterministic eval (the presets' own)")
    state = s.init_state()
    params, ns = state.learner.actor, state.obs_norm
    n, e, length = cfg.num_envs, cfg.eval_episodes, env.episode_length
    iters_between = cfg.iters_between_evals()
    slots = beside.num_slots(length, iters_between)  # the run's with --eval-beside
    train_envs = jax.jit(lambda k: env.reset(k, n))(jax.random.PRNGKey(1))
    idle = jax.jit(lambda p, m: beside.init(env, slots, e, p, m))(params, ns)

    def step_beside(es, ev, k):
        """`--eval-beside`'s step (`beside.step`): the training rows act with the policy's
        samples, the eval rows with each slot's frozen policy's mode."""
        return beside.step(env, es, pr.policy_sample(params, ns, es.obs, k), ev, pr.policy_mode)

    @jax.jit
    def train_only(envs, key):
        def body(es, k):
            return env.step(es, pr.policy_sample(params, ns, es.obs, k)), None

        return jax.lax.scan(body, envs, jax.random.split(key, steps))[0]

    @jax.jit
    def joined(envs, ev, key):
        """Every slot evaluating (started, so all of them act and record)."""
        for i in range(slots):
            ev = beside.start(ev, env, i, jax.random.PRNGKey(5 + i), params, ns)
        body = lambda carry, k: (step_beside(*carry, k), None)
        return jax.lax.scan(body, (envs, ev), jax.random.split(key, steps))[0]

    @jax.jit
    def episode_beside(envs, ev, key):
        """An eval run as `--eval-beside` runs it: started in slot 0 with the eval program's
        key (`beside.start`), stepped for the episode length beside training, its record."""
        ev = beside.start(ev, env, 0, key, params, ns)
        body = lambda carry, k: (step_beside(*carry, k), None)
        keys = jax.random.split(jax.random.PRNGKey(4), env.episode_length)
        return jax.lax.scan(body, (envs, ev), keys)[0][1]

    eval_fn, eval_args = make_eval_fn(s), (params, ns, eval_key(cfg, 0))
    key = jax.random.PRNGKey(3)
    yield {
        "env": cfg.env, "num_envs": n, "eval_episodes": e, "episode_length": length,
        "slots": slots, "iters_between_evals": iters_between, "steps": steps,
        "device": jax.devices()[0].device_kind,
    }  # fmt: skip
    # The question first (each piece compiles its own program: ~20-60 s each on a GPU).
    train_first, train_s = median_s(train_only, train_envs, key, reps=repeats)
    beside_first, beside_s = median_s(joined, train_envs, idle, key, reps=repeats)
    extra_ms = 1000 * (beside_s - train_s) / steps
    yield {
        "train_ms_per_step": 1000 * train_s / steps, "train_compile_plus_first_s": train_first,
        "beside_ms_per_step": 1000 * beside_s / steps, "beside_compile_plus_first_s": beside_first,
        "beside_extra_ms_per_step": extra_ms, "beside_s_per_eval": extra_ms * iters_between / 1000,
    }  # fmt: skip
    eval_first, eval_s = median_s(eval_fn, *eval_args, reps=repeats)
    yield {"eval_program_s": eval_s, "eval_compile_plus_first_s": eval_first,
           "eval_ms_per_step": 1000 * eval_s / length}  # fmt: skip
    # Do the eval's envs stepped beside training return what the program does? (the same
    # reset key and policy; the batch's size may change XLA's kernels, so floats may part)
    returns, lengths = jax.device_get(eval_fn(*eval_args))
    b_returns, b_lengths = beside.results(episode_beside(train_envs, idle, eval_args[2]), 0)
    yield {
        "beside_returns_equal": bool((returns == b_returns).all()),
        "beside_lengths_equal": bool((lengths == b_lengths).all()),
        "beside_return_max_abs_diff": float(abs(returns - b_returns).max()),
        "eval_return_mean": float(returns.mean()), "beside_return_mean": float(b_returns.mean()),
    }  # fmt: skip
    # The eval program as init is compiled (no GPU autotuning): its compile and its speed.
    t = time.perf_counter()
    untuned = eval_fn.lower(*eval_args).compile(compiler_options=INIT_COMPILER_OPTIONS)
    untuned_compile_s = time.perf_counter() - t
    untuned_s = median_s(untuned, *eval_args, reps=repeats)[1]
    yield {"eval_untuned_compile_s": untuned_compile_s, "eval_untuned_s": untuned_s}


LINES = (  # (the key its piece brings, the line): printed once its piece has been measured
    ("num_envs", "{env} on {device}: {num_envs} envs, an eval of {eval_episodes} episodes "
     "every {iters_between_evals} vectorised steps ({slots} slots beside)"),
    ("beside_ms_per_step", "  training envs     {train_ms_per_step:.2f} ms a step\n"
     "  with eval rows    {beside_ms_per_step:.2f} ms a step (+{beside_extra_ms_per_step:.3f} ms: "
     "{beside_s_per_eval:.3f} s an eval)"),
    ("eval_program_s", "  eval program      {eval_program_s:.3f} s an eval "
     "({eval_ms_per_step:.2f} ms a step)"),
    ("beside_returns_equal", "  beside's episodes against the program's: returns equal "
     "{beside_returns_equal}, lengths equal {beside_lengths_equal}, max |diff| "
     "{beside_return_max_abs_diff:.3g} (means {eval_return_mean:.2f}, {beside_return_mean:.2f})"),
    ("eval_untuned_s", "  the same, untuned {eval_untuned_s:.3f} s an eval "
     "(compiled in {eval_untuned_compile_s:.1f} s)"),
)  # fmt: skip


def main() -> int:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200, help="vectorised steps a timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("eval_beside.json"))
    a = p.parse_args(argv[:split])
    if a.steps < 1 or a.repeats < 1:
        p.error("--steps and --repeats must be at least 1")
    row: dict = {}
    for piece in measure(argv[split + 1 :] or ["--env", "ant"], a.steps, a.repeats):
        row |= piece  # written as it comes, so a call cut short keeps what was measured
        a.out.write_text(json.dumps(row, indent=1))
        for key, line in LINES:
            if key in piece:
                print(line.format(**row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
