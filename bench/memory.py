"""Device memory of a training run, by part and per env, at several `--num-envs`.

For each size: the training state's bytes by part (replay buffer, env states, learner, the
rest), read from the shapes `init` returns (no arrays are made, so it is exact on any
backend), and per env. With `--compile`, also XLA's own account of the compiled `train_chunk`
on this backend (its arguments, outputs, aliased = donated, and temporaries), which on a GPU
is what the card must hold beside the state; on a CPU the temporaries are only indicative.

Any `run.py` flag after `--` applies to every size (the env's preset is the default):

    python -m bench.memory --sizes 256 1024 2048 4096 8192 --out $OUT/memory.json -- --env ant
    python -m bench.memory --sizes 8 --compile -- --env ant --preset smoke   # CPU
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

GB = 2**30


def nbytes(tree) -> int:
    import jax

    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def measure(run_flags: list[str], num_envs: int, compile_: bool) -> dict:

    from fpdrl_mjx import cli
    from fpdrl_mjx.setup import setup

    s = setup(*cli.parse([*run_flags, "--num-envs", str(num_envs)]))
    cfg, state = s.cfg, s.programs.abstract_state
    parts = {"buffer": state.buffer, "env": state.env, "learner": state.learner}
    row = {k: nbytes(v) for k, v in parts.items()}
    row["rest"] = nbytes(state) - sum(row.values())
    row.update(num_envs=num_envs, state=nbytes(state), physics=cfg.physics,
               buffer_size=cfg.buffer_size, env_per_env=row["env"] / num_envs)  # fmt: skip
    if compile_:
        compiled = s.programs.train_chunk.lower(state, s.hyper, cfg.iters_per_chunk()).compile()
        m = compiled.memory_analysis()
        if m is not None:
            row.update(
                argument=m.argument_size_in_bytes, output=m.output_size_in_bytes,
                alias=m.alias_size_in_bytes, temp=m.temp_size_in_bytes,
            )  # fmt: skip
    return row


def main() -> int:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[256, 1024, 2048, 4096, 8192])
    p.add_argument("--compile", action="store_true", help="also XLA's memory analysis")
    p.add_argument("--out", type=Path, default=Path("memory.json"))
    a = p.parse_args(argv[:split])
    run_flags = argv[split + 1 :]

    import jax

    from fpdrl_mjx.config import ConfigError

    rows = []
    for n in a.sizes:
        try:
            rows.append(measure(run_flags, n, a.compile))
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(rows[-1]), flush=True)
    a.out.write_text(json.dumps({"backend": jax.default_backend(), "flags": run_flags,
                                 "rows": rows}, indent=1))  # fmt: skip
    print(f"\n{jax.default_backend()}, run.py {' '.join(run_flags)} (GiB)")
    cols = ["buffer", "env", "learner", "state"] + (["temp"] if a.compile else [])
    print("num_envs " + " ".join(f"{c:>8}" for c in cols) + "  env KiB/env")
    for r in rows:
        vals = " ".join(f"{r[c] / GB:8.3f}" if c in r else f"{'-':>8}" for c in cols)
        print(f"{r['num_envs']:8} {vals}  {r['env_per_env'] / 1024:11.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
