"""Cost of the flow actor's log-prob: trace modes x action dims x matmul dtypes.

Times one actor update's worth of work in isolation: `sample` (K Euler steps with the density
bookkeeping) forward, and the gradient of the SAC actor objective mean(alpha * log pi - Q(a))
with a fixed random critic, for `exact`, `hutchinson`, `hutchinson2` and `logdet` at d = 8 (ant)
and 17 (humanoid), float32 and bfloat16 matmuls. Each timing is the median over repeats after a
warm-up call, with device sync. Run on the GPU:

    python -m bench.logprob --batch-size 8192 --out $OUT/logprob.json
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from bench._timing import median_s
from fpdrl_mjx.networks import make_critic, make_flow_actor


def measure(d: int, obs_dim: int, trace: str, dtype: str, a: argparse.Namespace) -> dict:
    dt = jnp.dtype(dtype)
    actor = make_flow_actor(
        d,
        flow_steps=a.flow_steps,
        d_model=a.d_model,
        num_layers=a.num_layers,
        trace=trace,
        dtype=dt,
    )
    critic = make_critic(32, hidden=(256, 256, 256), dtype=dt)
    obs = jax.random.normal(jax.random.key(0), (a.batch_size, obs_dim))
    params = actor.init(jax.random.key(1), obs)
    cparams = critic.init(jax.random.key(2), obs, jnp.zeros((a.batch_size, d)))
    key = jax.random.key(3)

    def loss(p):
        act, logp = actor.sample(p, obs, key)
        q = jnp.min(jnp.mean(critic.apply(cparams, obs, act), axis=-1), axis=0)  # [B]
        return jnp.mean(0.1 * logp - q)

    fwd = jax.jit(lambda p: actor.sample(p, obs, key))
    grad = jax.jit(jax.grad(loss))
    c_fwd, s_fwd = median_s(fwd, params, reps=a.reps)
    c_grad, s_grad = median_s(grad, params, reps=a.reps)
    return {
        "action_dim": d, "trace": trace, "dtype": dtype, "batch": a.batch_size,
        "sample_ms": 1e3 * s_fwd, "actor_grad_ms": 1e3 * s_grad,
        "compile_sample_s": c_fwd, "compile_grad_s": c_grad,
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--dims", type=int, nargs="+", default=[8, 17], help="action dims (ant 8, humanoid 17)"
    )
    p.add_argument("--traces", nargs="+", default=["exact", "hutchinson", "hutchinson2", "logdet"])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--batch-size", type=int, default=8192)
    p.add_argument("--flow-steps", type=int, default=4)
    p.add_argument("--d-model", type=int, default=64)
    p.add_argument("--num-layers", type=int, default=2)
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--out", default="logprob.json")
    a = p.parse_args()
    obs_dims = {8: 27, 17: 244}  # ant's and humanoid's observation sizes; others: 4 * d
    rows = []
    for d in a.dims:
        for dtype in a.dtypes:
            for trace in a.traces:
                rows.append(measure(d, obs_dims.get(d, 4 * d), trace, dtype, a))
                print(json.dumps(rows[-1]), flush=True)
                with open(a.out, "w") as f:
                    json.dump(
                        {"device": str(jax.devices()[0]), "args": vars(a), "rows": rows},
                        f,
                        indent=1,
                    )
    base = {(r["action_dim"], r["dtype"]): r for r in rows if r["trace"] == "exact"}
    print(f"\n{jax.devices()[0].device_kind}, batch {a.batch_size}, K = {a.flow_steps}")
    print(
        f"{'d':>3} {'dtype':9} {'trace':11} {'sample ms':>10} {'grad ms':>9} {'grad / exact':>13}"
    )
    for r in rows:
        ex = base.get((r["action_dim"], r["dtype"]))
        ratio = r["actor_grad_ms"] / ex["actor_grad_ms"] if ex else float("nan")
        print(
            f"{r['action_dim']:>3} {r['dtype']:9} {r['trace']:11} {r['sample_ms']:>10.2f} "
            f"{r['actor_grad_ms']:>9.2f} {ratio:>13.2f}"
        )


if __name__ == "__main__":
    main()
