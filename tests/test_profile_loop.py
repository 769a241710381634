"""bench/profile_loop.py's attribution of compiled instructions to the loop's named scopes (the
parsing only: the timings are a benchmark's, run, not asserted)."""

import jax
import jax.numpy as jnp

from bench import profile_loop as P


def test_scope_of_takes_the_innermost_scope_through_transformations():
    assert P.scope_of("jit(train_chunk)/while/body/critic_update/dot_general") == "critic_update"
    assert P.scope_of("jit(f)/transpose(jvp(actor_update))/mul") == "actor_update"
    assert P.scope_of("jit(f)/act/cond/branch_1/critic_target/add") == "critic_target"
    assert P.scope_of("jit(f)/while/body/split") == "other"
    # the flow's own scopes, within the loop's
    assert P.scope_of("jit(f)/actor_update/transpose(jvp(velocity))/dot") == "actor_update/velocity"
    assert P.scope_of("jit(f)/actor_update/velocity/slogdet/lu") == "actor_update/slogdet"
    assert P.scope_of("jit(f)/velocity/critic_target/add") == "critic_target"


def test_instruction_scopes_of_a_compiled_module():
    def f(x):
        with jax.named_scope("critic_update"):
            y = jnp.tanh(x @ x.T)
        with jax.named_scope("env_step"):
            y = jax.lax.fori_loop(0, 3, lambda i, v: jnp.sin(v) * 2.0, y)
        return y.sum()

    text = jax.jit(jax.grad(f)).lower(jnp.ones((8, 8))).compile().as_text()
    scopes = P.instruction_scopes(text)
    found = set(scopes.values())
    assert {"critic_update", "env_step"} <= found
    assert None in found  # the while loop: its events enclose its body's, so it is skipped
    assert all(v is None or v in (*P.SCOPES, "other", P.NO_METADATA) for v in found)


def test_the_preset_profile_is_the_run_of_the_default_command_without_evals_or_saves():
    # every setting the command's (`--algo sac` for the sac variant), but the schedule: one
    # chunk of random acting, two of learning, no evals, no saves
    import argparse
    import dataclasses

    from fpdrl_mjx.cli import parse

    a = argparse.Namespace(env="ant", num_envs=16, batch_size=1024, updates=None,
                           buffer_size=None, iters_per_chunk=4)  # fmt: skip
    schedule = {"learning_starts": 64, "log_every": 64, "total_steps": 192, "eval_every": 0,
                "eval_episodes": 0, "eval_beside": False, "checkpoint_every": 0,
                "checkpoint_buffer": False}  # fmt: skip
    for variant, extra in (("fpdrl", []), ("sac", ["--algo", "sac"])):
        run, _ = parse(["--env", "ant", "--num-envs", "16", "--batch-size", "1024", *extra])
        cfg = P.preset_config(a, variant)
        assert cfg == dataclasses.replace(run, **schedule), variant
        assert (cfg.actor, cfg.critic) == P.VARIANTS[variant]
    assert (cfg.flow_steps, cfg.actor_batch_size) == (2, 512)  # the ant preset's, not Config's
