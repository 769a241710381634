"""How fast does each actor fit the SAC objective for a known critic? (CPU, a few minutes.)

The actor's half of SAC alone, with no critic to learn and no environment: states s ~ N(0, I_4),
a fixed Q(s, a) = -20 |a - mu(s)|^2 with mu(s) = 0.8 tanh(s W) inside the action box, and a
fixed temperature, so the best policy is known (about N(mu(s), alpha / 40) per dimension) and
its loss E[alpha log pi(a|s) - Q(s, a)] is ~0.12 per action dimension. Each variant takes the
same Adam steps from the same seeds; the table shows the loss along the way (lower is better),
and, on held-out states, the final policy's E[-Q] (how close its actions are to mu(s)), two
entropies (the one its loss used and the true one, from the exact log|det| of each Euler step,
`--trace logdet`) and the loss at the true entropy. Where the entropies differ, the actor was
optimised against a density that is not its sampler's, and only the true loss compares.

    python -m bench.probes.actor_probe --dims 1 6 --out probe.json

With `--auto-alpha estimate|true` the temperature is not fixed but tuned by SAC's rule towards
entropy -d, on the log pi the loss uses (as the trainer does) or on the sampler's exact density,
starting at `--init-alpha`; the table then shows alpha's path and where the entropies ended.

Variants: `gaussian` (the SAC actor), `flow` (our velocity Transformer, `--trace` as given),
`flow-logdet`, and `flow-before[-logdet]` (the earlier velocity network: a LayerNorm
in front of the head, the state reaching the action token only through attention), which is
what BENCHMARKS.md compares against. A variant may carry settings after a colon,
`flow:lr=1e-3,out_init_scale=1,obs_hidden=256x256,flow_steps=2,d_model=128,num_layers=1`
(`gaussian:lr=...,hidden=256x256x256`), to ask what holds the flow's fitting back: its
learning rate, its initialisation, its state encoder, its steps. `--obs-dim` and
`--teacher mlp` (mu(s) a random 2-layer tanh MLP of the state, a map closer to a locomotion
policy's than the default's one-layer tanh(s W)) make the state side harder; `fit` is E[-Q]
on held-out states at each mark (how close the policy's actions are to mu(s)).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from fpdrl_mjx.networks import Actor, make_flow_actor, make_gaussian_actor
from fpdrl_mjx.networks import flow_reference as R
from fpdrl_mjx.networks.euler import mixed_orientation
from fpdrl_mjx.networks.velocity import sinusoidal_time_features

ALPHA, Q_SCALE = 0.05, 20.0
VARIANTS = ["gaussian", "flow", "flow-logdet", "flow-before", "flow-before-logdet"]


class VelocityBefore(R.FlowVelocityNet):
    """The earlier velocity net: one head, behind a LayerNorm; no state in the action token (on
    the per-sample reference network, whose modules it calls one by one)."""

    def velocity(self, t: jax.Array, a: jax.Array, s_tok: jax.Array) -> jax.Array:
        a_tok = self.action_embed(a)
        t_tok = self.time_embed(sinusoidal_time_features(t, self.time_features))
        x = jnp.stack([a_tok, t_tok, s_tok], axis=0) + self.token_embed
        for block in self.blocks:
            x = block(x)
        return self.head(self.final_ln(x[0])).astype(a.dtype)


def parse_variant(spec: str) -> tuple[str, dict]:
    """'flow:lr=1e-3,obs_hidden=256x256' -> ('flow', {'lr': 1e-3, 'obs_hidden': (256, 256)})."""
    name, _, rest = spec.partition(":")
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r}; valid: {', '.join(VARIANTS)}")
    kw = {}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        if k in ("obs_hidden", "hidden"):
            kw[k] = tuple(int(x) for x in v.split("x"))
        elif k in ("flow_steps", "d_model", "num_layers", "num_heads"):
            kw[k] = int(v)
        elif k in ("lr", "out_init_scale"):
            kw[k] = float(v)
        else:
            raise SystemExit(f"unknown setting {k!r} in variant {spec!r}")
    return name, kw


def make_actor(name: str, d: int, trace: str, net: dict, kw: dict) -> Actor:
    kw = {k: v for k, v in kw.items() if k != "lr"}
    if name == "gaussian":
        return make_gaussian_actor(d, **kw)
    mode = "logdet" if name.endswith("-logdet") else trace
    if name.startswith("flow-before"):  # the reference sampler and density around the old net
        return R.flow_actor(VelocityBefore(action_dim=d, **net), flow_steps=4, trace=mode)
    return make_flow_actor(d, trace=mode, **{**net, **kw})


def teacher(kind: str, obs_dim: int, d: int):
    """mu(s) in (-0.8, 0.8)^d: tanh(s W) (`tanh`), or a random 2-layer tanh MLP (`mlp`)."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(7), 3)
    if kind == "tanh":
        w = 0.8 * jax.random.normal(k1, (obs_dim, d))
        return lambda s: 0.8 * jnp.tanh(s @ w)
    w1 = jax.random.normal(k1, (obs_dim, 256)) * 1.5 / jnp.sqrt(obs_dim)
    w2 = jax.random.normal(k2, (256, 256)) * 1.5 / 16.0
    w3 = jax.random.normal(k3, (256, d)) * 1.5 / 16.0
    return lambda s: 0.8 * jnp.tanh(jnp.tanh(jnp.tanh(s @ w1) @ w2) @ w3)


def probe(spec: str, d: int, a: argparse.Namespace) -> dict:
    name, kw = parse_variant(spec)
    net = dict(d_model=a.d_model, num_layers=a.num_layers, num_heads=4)
    actor = make_actor(name, d, a.trace, net, kw)
    obs_dim = a.obs_dim
    mu = teacher(a.teacher, obs_dim, d)
    q = lambda s, act: -Q_SCALE * jnp.sum(jnp.square(act - mu(s)), -1)
    params = actor.init(jax.random.PRNGKey(a.seed), jnp.zeros((1, obs_dim)))
    opt, alpha_opt = optax.adam(kw.get("lr", a.lr)), optax.adam(a.alpha_lr)
    auto = a.auto_alpha != "off"

    def loss(p, log_alpha, key):
        k_s, k_a = jax.random.split(key)
        s = jax.random.normal(k_s, (a.batch_size, obs_dim))
        act, logp = actor.sample(p, s, k_a)
        alpha = jnp.exp(log_alpha) if auto else ALPHA
        if a.auto_alpha == "true":  # the temperature sees the sampler's exact density
            logp_alpha = actor.sample_exact(p, s, k_a)[1]
        else:
            logp_alpha = logp
        return jnp.mean(alpha * logp - q(s, act)), jax.lax.stop_gradient(logp_alpha)

    @jax.jit
    def step(p, o, log_alpha, ao, key):
        alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
        (value, logp_alpha), g = jax.value_and_grad(loss, has_aux=True)(p, log_alpha, key)
        upd, o = opt.update(g, o, p)
        # SAC's temperature loss -alpha (log pi + H_target), H_target = -d, as the trainer's.
        al_grad = jax.grad(lambda la: -jnp.exp(la) * jnp.mean(logp_alpha - d))(log_alpha)
        al_upd, ao = alpha_opt.update(al_grad, ao, log_alpha)
        log_alpha = optax.apply_updates(log_alpha, al_upd) if auto else log_alpha
        return optax.apply_updates(p, upd), o, log_alpha, ao, value, alpha

    log_alpha = jnp.log(jnp.float32(ALPHA if not auto else a.init_alpha))
    opt_state, alpha_state = opt.init(params), alpha_opt.init(log_alpha)
    key, curve, alphas, fit = jax.random.PRNGKey(a.seed + 1), {}, {}, {}
    folds, fold_states = {}, {}
    s_held = jax.random.normal(jax.random.PRNGKey(5), (4096, obs_dim))  # states not trained on
    sample = jax.jit(actor.sample)
    # the flow's fraction of Euler steps with det(I + dt J) <= 0 on held-out states: where a
    # map folds, the exact log|det| is not its density (it overstates the entropy); and the
    # share of 64 held-out states whose 64 paths disagree in that sign (their maps fold; a
    # reflection flags all of a state's paths or none)
    fold = None
    if actor.sample_exact_folds is not None:
        fold = jax.jit(lambda p, s, k: actor.sample_exact_folds(p, s, k)[2])  # [K, B] flags
    s_rep = jnp.repeat(s_held[:64], 64, axis=0)
    t0 = time.perf_counter()
    for i in range(1, a.steps + 1):
        key, k = jax.random.split(key)
        params, opt_state, log_alpha, alpha_state, value, alpha = step(
            params, opt_state, log_alpha, alpha_state, k
        )
        if i in a.marks or i == a.steps:
            curve[i], alphas[i] = float(value), float(alpha)
            fit[i] = -float(jnp.mean(q(s_held, sample(params, s_held, jax.random.PRNGKey(6))[0])))
            if fold is not None:
                folds[i] = float(jnp.mean(fold(params, s_held, jax.random.PRNGKey(6))))
                flags = fold(params, s_rep, jax.random.PRNGKey(7))
                fold_states[i] = float(jnp.mean(mixed_orientation(flags, 64)))
    wall = time.perf_counter() - t0
    s = s_held
    act, logp = sample(params, s, jax.random.PRNGKey(6))
    # The same key, so the same actions, with the sampler's exact density.
    logp_true = jax.jit(actor.sample_exact)(params, s, jax.random.PRNGKey(6))[1]
    h_used, h_true = -float(jnp.mean(logp)), -float(jnp.mean(logp_true))
    neg_q = -float(jnp.mean(q(s, act)))
    return {"variant": spec, "d": d, "loss": curve, "alpha": alphas, "fit": fit, "neg_q": neg_q,
            "wall_s": wall, "entropy_used": h_used, "entropy_true": h_true, "folds": folds,
            "fold_states": fold_states, "loss_true": neg_q - ALPHA * h_true}  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dims", type=int, nargs="+", default=[1, 6])
    p.add_argument("--variants", nargs="+", default=VARIANTS)
    p.add_argument("--trace", default="exact", help="`flow` and `flow-before`'s trace mode")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--marks", type=int, nargs="+", default=[100, 300, 700])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--d-model", type=int, default=32, help="the smoke preset's velocity net")
    p.add_argument("--num-layers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--obs-dim", type=int, default=4)
    p.add_argument("--teacher", choices=["tanh", "mlp"], default="tanh")
    p.add_argument(
        "--auto-alpha", choices=["off", "estimate", "true"], default="off",
        help="tune the temperature towards entropy -d (SAC's rule) on the log pi the loss uses "
        "(estimate) or on the sampler's exact density (true), instead of alpha fixed at 0.05",
    )  # fmt: skip
    p.add_argument("--init-alpha", type=float, default=1.0)
    p.add_argument("--alpha-lr", type=float, default=3e-3)
    p.add_argument("--out", type=Path, default=Path("actor_probe.json"))
    a = p.parse_args()
    rows = []
    for d in a.dims:
        for v in a.variants:
            rows.append(probe(v, d, a))
            r = rows[-1]
            print(f"d={d} {v}: loss {r['loss']}  fit {r['fit']}  H used {r['entropy_used']:.2f} "
                  f"true {r['entropy_true']:.2f}  folds {r['folds']}  "
                  f"fold states {r['fold_states']}  ({r['wall_s']:.0f} s)",
                  flush=True)  # fmt: skip
            a.out.write_text(json.dumps({"args": vars(a) | {"out": str(a.out)}, "rows": rows}))
    a.out.write_text(json.dumps({"args": vars(a) | {"out": str(a.out)}, "rows": rows}, indent=1))
    marks = sorted(rows[0]["loss"], key=int)
    if a.auto_alpha != "off":  # the temperature's path and where the entropy ended
        print(f"\nalpha tuned to entropy -d on the {a.auto_alpha} log pi; alpha at step "
              f"{' / '.join(map(str, marks))}")  # fmt: skip
        print("| d | actor | alpha | final E[-Q] | entropy used / true (target -d) |")
        print("| --- | --- | --- | --- | --- |")
        for r in rows:
            al = " / ".join(f"{r['alpha'][m]:.4f}" for m in marks)
            h = f"{r['entropy_used']:.2f} / {r['entropy_true']:.2f}"
            print(f"| {r['d']} | {r['variant']} | {al} | {r['neg_q']:.3f} | {h} |")
        return 0
    print(f"\nloss E[alpha log pi - Q] at step {' / '.join(map(str, marks))} (alpha {ALPHA})")
    print("| d | actor | training loss | E[-Q] held out (fit) | entropy used / true | true final "
          "loss |\n| --- | --- | --- | --- | --- | --- |")  # fmt: skip
    for r in rows:
        loss = " / ".join(f"{r['loss'][m]:.3f}" for m in marks)
        fit = " / ".join(f"{r['fit'][m]:.3f}" for m in marks)
        h = f"{r['entropy_used']:.2f} / {r['entropy_true']:.2f}"
        print(f"| {r['d']} | {r['variant']} | {loss} | {fit} | {h} |", end="")
        print(f" {r['loss_true']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
