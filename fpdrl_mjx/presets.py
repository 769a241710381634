"""Per-task settings presets: plain data, applied under any flag the user gives.

Each env's preset of the same name is its default; `--preset NAME` picks another. Values not
named here fall back to `Config`'s defaults. `smoke` is the tiny CPU setting used in the README.
"""

from __future__ import annotations

from typing import Any

# Step counts are whole chunks (--log-every), so that no run needs a second, shorter program
# for its last chunk: 10,223,616 is 39 chunks of 262,144 (~10M). Ant and humanoid run for
# about 9 minutes of a first run on an H100, compile and evals included, the horizon their
# results are measured at beside Brax PPO's: 45,088,768 = 172 chunks (ant's ~94.5k env-steps/s
# after a ~1-minute start) and 30,670,848 = 117 (what humanoid's run reached by 9 minutes).

# Locomotion on a GPU: thousands of envs, large batches, a few updates per vectorised step. An
# eval averages 128 episodes, as Brax's PPO and SAC do (their num_eval_envs): with 10, one fall
# moves an ant's eval by hundreds, and a best eval by a wall-clock mark then rewards the noise.
# The evals step beside training, in its own env steps (--eval-beside): in their own program
# they paused ant's training for ~12% of its wall-clock, beside it they cost ~5% of its
# updates/s. Where a run cannot take them so (several devices, sampled evals), they run in
# their own program.
LOCOMOTION: dict[str, Any] = dict(
    num_envs=2048, batch_size=8192, updates_per_step=8, total_steps=10_223_616, eval_episodes=128,
    eval_beside=True,
)  # fmt: skip

# The flow's update is the loop's cost at that scale, so the flow's settings buy updates/s
# (measured on ant, d = 8; BENCHMARKS.md has the runs, docs/logprob.md the densities):
# - the actor's gradient (and the temperature's) on 512 rows of each batch: the critic's update
#   on all 8192 learns as much per update with the actor on 2048, 1024 or 512 rows, and 512
#   runs 1.6x the updates/s of 2048 with the exact density below;
# - K = 2 Euler steps: half the flow's work again;
# - the exact density (logdet) in the actor's and temperature's losses, on those rows: with a
#   trace estimate there the flow inflates the estimate, far above its true entropy, and the
#   temperature follows the estimate down; the critic's target keeps hutchinson2 (with the
#   paper's trace, `auto`, training collapsed on ant);
# - one Transformer block in the velocity field, not two: a third of the flow's FLOPs, 1.7x the
#   updates/s on ant, and the same train return per env step.
# `--preset paper` gives the paper's K = 4, trace and whole batch, and two blocks.
FLOW_AT_SCALE: dict[str, Any] = dict(
    trace="hutchinson2", actor_batch_size=512, flow_steps=2, actor_log_prob="exact", num_layers=1
)
# The critics' LayerNorm (FastTD3's and FastSAC's critics): on ant it lifts the train return per
# env step past the plateau the flow reaches without it (near 2,100 from ~8M env steps on).
CRITIC_AT_SCALE: dict[str, Any] = dict(critic_layer_norm=True)
# Ant's and humanoid's results are measured with an eval every 1M env steps (two eval slots
# beside training, as an episode lasts 2M), so their default command is that run.
EVAL_AS_MEASURED: dict[str, Any] = dict(eval_every=1_048_576)

PRESETS: dict[str, dict[str, Any]] = {
    # ant's critics step at 1e-3 (SAC's 3e-4 elsewhere): at the same updates/s, it learned more
    # per env step on 3 seeds (two of them to 40M of its 45M; the actor at 1e-3 did not)
    "ant": {
        **LOCOMOTION,
        **FLOW_AT_SCALE,
        **CRITIC_AT_SCALE,
        **EVAL_AS_MEASURED,
        "total_steps": 45_088_768,
        "critic_lr": 1e-3,
    },
    "halfcheetah": LOCOMOTION,
    "hopper": LOCOMOTION,
    "walker2d": LOCOMOTION,
    # humanoid (d = 17) takes ant's flow and critic settings: by bench.flow_cost's account
    # ~15 GFLOP of flow per update against ~43 with two blocks and ~141 with K = 4, `auto`
    # (Hutchinson at d > 6) and the actor on the whole batch, and the same gaming where an
    # estimate is in the actor's loss (measured against Brax PPO, not against those settings)
    "humanoid": {
        **LOCOMOTION,
        **FLOW_AT_SCALE,
        **CRITIC_AT_SCALE,
        **EVAL_AS_MEASURED,
        "total_steps": 30_670_848,
        "reward_scale": 0.1,
    },
    "HalfCheetah-v4": LOCOMOTION,
    "Hopper-v4": LOCOMOTION,
    "Walker2d-v4": LOCOMOTION,
    # Short-horizon / low-dimensional tasks need far fewer envs.
    "inverted_pendulum": dict(
        num_envs=128,
        batch_size=1024,
        updates_per_step=4,
        total_steps=1_015_808,
        learning_starts=8192,
        log_every=32_768,
        eval_every=262_144,
        buffer_size=1_048_576,
    ),
    "reacher": dict(
        num_envs=512,
        batch_size=4096,
        updates_per_step=4,
        total_steps=5_111_808,
        learning_starts=32_768,
        log_every=131_072,
        eval_every=1_048_576,
    ),
    # Toy tasks (pure JAX) and the CPU smoke setting.
    "point": dict(
        num_envs=16,
        batch_size=256,
        updates_per_step=1,
        total_steps=102_400,
        learning_starts=2048,
        buffer_size=131_072,
        log_every=4096,
        eval_every=32_768,
        episode_length=200,
    ),
    "multimodal": dict(
        num_envs=64,
        batch_size=256,
        updates_per_step=1,
        total_steps=65_536,
        learning_starts=1024,
        buffer_size=65_536,
        init_alpha=0.1,  # the demo's settings were tuned with it (fpdrl_mjx/demos/multimodal.py)
        log_every=4096,
        eval_every=0,
        episode_length=1,
        gamma=0.0,
    ),
    "smoke": dict(
        num_envs=8,
        batch_size=64,
        updates_per_step=8,
        total_steps=4000,
        learning_starts=500,
        buffer_size=65_536,
        log_every=400,
        eval_every=400,  # the first eval, before learning starts, is the untrained policy's
        eval_episodes=4,
        d_model=32,  # a small velocity Transformer: the flow is ~17x a Gaussian per CPU update
        num_layers=1,
        # the sampler's exact density (at d = 1 as cheap as the trace): with the trace, the
        # entropy the losses and the temperature saw ran ~9 nats above the policy's own on
        # inverted_pendulum as the flow contracted (docs/logprob.md)
        trace="logdet",
    ),
}
# gymnasium's v4 tasks (envs/gym_v4.py) at the scale of their Brax counterparts.
PRESETS["InvertedPendulum-v4"] = PRESETS["inverted_pendulum"]
# The pure-JAX cart-pole (the baselines' learning tests) at the smoke setting.
PRESETS["cartpole"] = PRESETS["smoke"]
PRESETS["Ant-v4"] = LOCOMOTION
PRESETS["Humanoid-v4"] = PRESETS["humanoid"]
PRESETS["Reacher-v4"] = {**PRESETS["reacher"], "episode_length": 50}  # gymnasium's TimeLimit


# The paper's algorithm with standard SAC's values (its Table 1 setting), whatever the env's
# own preset tunes: `--preset paper` keeps the env's scale (envs, batch, updates, steps) and
# takes these.
PAPER: dict[str, Any] = dict(
    gamma=0.99,
    tau=0.005,
    actor_lr=3e-4,
    critic_lr=3e-4,
    alpha_lr=3e-4,
    init_alpha=1.0,
    target_entropy=None,  # -|A|
    policy_delay=1,
    actor_batch_size=None,  # the whole batch
    critic_hidden=(256, 256, 256),
    critic_layer_norm=False,
    num_quantiles=32,
    flow_steps=4,
    num_layers=2,  # the velocity Transformer's default (the paper does not give its size)
    trace="auto",  # exact trace up to 6 action dims, Hutchinson above
    actor_log_prob="trace",
    reward_scale=1.0,
)
# The scale settings a preset may keep under `--preset paper` (and how its evals run).
SCALE = ("num_envs", "batch_size", "updates_per_step", "total_steps", "learning_starts",
         "log_every", "eval_every", "eval_episodes", "eval_beside", "buffer_size",
         "episode_length")  # fmt: skip
# The paper's protocol on gymnasium's v4 tasks (its Table 1: "one million" training steps, the
# best eval of the last 10% of training, 10 episodes an eval): SAC's regime of one env and one
# update of batch 256 per env step, a 1M replay buffer, 10,000 steps of uniform random actions
# before the first update, and an eval every 10,000 steps: 11 in the last 10% (900k to 1M).
# (`--num-envs N --updates-per-step N` keeps one update per env step with N x fewer sequential
# env steps.)
PAPER_PROTOCOL: dict[str, Any] = dict(
    num_envs=1,
    updates_per_step=1,
    batch_size=256,
    total_steps=1_000_000,
    learning_starts=10_000,
    buffer_size=1_000_000,
    log_every=10_000,
    eval_every=10_000,
    eval_episodes=10,
)


def preset_for(env: str, preset: str | None) -> dict[str, Any]:
    """The overrides for `preset` (or the env's own preset, or none); `paper`: the paper's
    algorithm values (PAPER) at the env's own scale, or, on gymnasium's v4 tasks, at the paper's
    protocol (PAPER_PROTOCOL). The episode length stays the task's (Reacher-v4: gymnasium's 50)
    whatever preset runs it."""
    own = PRESETS.get(env, {})
    if preset == "paper":
        scale = PAPER_PROTOCOL if env.endswith("-v4") else {k: own[k] for k in SCALE if k in own}
        chosen = {**scale, **PAPER}
    elif preset is None or preset in PRESETS:
        chosen = dict(PRESETS.get(preset or env, {}))
    else:
        from fpdrl_mjx.config import ConfigError

        raise ConfigError(
            f"--preset: got {preset!r}, expected one of "
            + ", ".join([*(p for p in PRESETS if not p.startswith("dmc/")), "dmc/...", "paper"])
        )
    if "episode_length" in own:
        chosen.setdefault("episode_length", own["episode_length"])
    return chosen


# MuJoCo Playground's DM Control suite (`dmc/<name>`, envs/playground.py): 1000-step episodes
# with rewards in [0, 1] a step, at the locomotion scale. envs' task table loads no JAX.
def _dmc_presets() -> None:
    from envs import DMC_NAMES

    for name in DMC_NAMES:
        PRESETS[f"dmc/{name}"] = LOCOMOTION


_dmc_presets()
