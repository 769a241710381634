"""The one gate for bad input: `validate` refuses a config (and what the process is asked to do
with it) with a one-line ConfigError naming the flag; the modules below trust what passed it."""

from __future__ import annotations

from fpdrl_mjx import sweep
from fpdrl_mjx.config import (
    ACTOR_LOG_PROBS,
    ACTORS,
    ALGOS,
    CRITICS,
    MATMUL_DTYPES,
    SACFLOW_VELOCITIES,
    TRACES,
    Config,
    ConfigError,
    RunControl,
    flag,
)

# Fields a resumed run may not change: they set the shapes of the saved state or the task.
FIXED_ON_RESTORE = (
    "env", "physics", "algo", "actor", "critic", "seed", "num_seeds", "sweep", "num_envs",
    "episode_length", "buffer_size", "flow_steps", "diffusion_steps", "sacflow_velocity",
    "d_model", "num_layers", "num_heads", "num_quantiles", "critic_hidden", "critic_layer_norm",
    "actor_hidden", "flow_encoder_layers",
    "normalize_obs", "max_grad_norm", "eval_beside",
)  # fmt: skip


def takes_actor_log_prob(cfg: Config) -> bool:
    """Whether --actor-log-prob chooses anything: a flow actor whose log-prob the SAC losses
    take (FP-DRL's and SAC's update; the other algorithms' actors have their own)."""
    return cfg.actor == "flow" and cfg.algo in ("fpdrl", "sac")


def can_eval_beside(cfg: Config, visible_devices: int) -> bool:
    """Whether a run can step its evals beside training (--eval-beside): deterministic evals to
    run, on one device (`visible_devices`: those the backend has, for --num-devices' default)."""
    return beside_obstacle(cfg, visible_devices) is None


def beside_obstacle(cfg: Config, default_devices: int) -> str | None:
    """What keeps a run's evals from stepping beside training (None: nothing);
    `default_devices`: the devices the run takes where --num-devices is not given."""
    devices = default_devices if cfg.num_devices is None else cfg.num_devices
    if not cfg.has_evals():
        return "the run has no evals (--eval-episodes or --eval-every is 0)"
    if not cfg.eval_deterministic:
        return "its evals sample their actions (--no-eval-deterministic)"
    if devices != 1:
        return f"it runs on {devices} devices"
    return None


def validate(
    cfg: Config,
    env_names: tuple[str, ...],
    num_devices: int = 1,
    visible_devices: int | None = None,
    control: RunControl | None = None,
) -> None:
    """Raise ConfigError (one line naming the flag) on the first bad value: the one place bad
    input is refused (the modules below trust what passed it).

    `num_devices` is the device count the run will shard over; `visible_devices` how many the
    backend has (checked against --num-devices when given).
    """
    run = RunControl() if control is None else control

    def need(ok: bool, field: str, allowed: str) -> None:
        if not ok:
            value = getattr(cfg, field) if hasattr(cfg, field) else getattr(run, field)
            raise ConfigError(f"{flag(field)}: got {value!r}, expected {allowed}")

    need(cfg.env in env_names, "env", "one of " + ", ".join(env_names))
    need(cfg.algo in ALGOS, "algo", "one of " + ", ".join(ALGOS))
    need(cfg.actor in ACTORS, "actor", "one of " + ", ".join(ACTORS))
    need(cfg.critic in CRITICS, "critic", "one of " + ", ".join(CRITICS))
    check_networks(cfg)
    need(cfg.sacflow_velocity in SACFLOW_VELOCITIES, "sacflow_velocity",
         "one of " + ", ".join(SACFLOW_VELOCITIES))  # fmt: skip
    need(cfg.trace in TRACES, "trace", "one of " + ", ".join(TRACES))
    need(cfg.actor_log_prob in ACTOR_LOG_PROBS, "actor_log_prob",
         "one of " + ", ".join(ACTOR_LOG_PROBS))  # fmt: skip
    need(cfg.actor_log_prob == "trace" or takes_actor_log_prob(cfg), "actor_log_prob",
         "trace unless --actor flow (only the flow's log-prob is an estimate)")  # fmt: skip
    need(cfg.matmul_dtype in MATMUL_DTYPES, "matmul_dtype", "one of " + ", ".join(MATMUL_DTYPES))
    for f in ("num_envs", "total_steps", "episode_length", "buffer_size", "batch_size"):
        need(getattr(cfg, f) > 0, f, "an integer > 0")
    for f in ("updates_per_step", "policy_delay", "flow_steps", "d_model", "num_layers",
              "diffusion_steps", "entropy_every", "entropy_samples"):  # fmt: skip
        need(getattr(cfg, f) >= 1, f, "an integer >= 1")
    need(
        cfg.num_heads >= 1 and cfg.d_model % cfg.num_heads == 0,
        "num_heads",
        "a divisor of --d-model",
    )
    need(cfg.num_quantiles >= 1, "num_quantiles", "an integer >= 1")
    need(cfg.hutchinson_probes >= 1, "hutchinson_probes", "an integer >= 1")
    need(cfg.auto_exact_max_dim >= 0, "auto_exact_max_dim", "an integer >= 0")
    need(cfg.learning_starts >= 0, "learning_starts", "an integer >= 0")
    need(
        cfg.learning_starts <= cfg.total_steps,
        "learning_starts",
        f"at most --total-steps ({cfg.total_steps})",
    )
    need(cfg.seed >= 0, "seed", "an integer >= 0")
    need(cfg.num_seeds >= 1, "num_seeds", "an integer >= 1")
    check_sweep(cfg, env_names, num_devices, visible_devices)
    need(cfg.total_steps < 2**31 - cfg.steps_per_chunk(), "total_steps", "below 2**31")
    need(cfg.num_devices is None or cfg.num_devices >= 1, "num_devices", "an integer >= 1")
    if visible_devices is not None:
        need(
            cfg.num_devices is None or cfg.num_devices <= visible_devices,
            "num_devices",
            f"at most the {visible_devices} visible device(s)",
        )
    need(
        cfg.num_envs % num_devices == 0,
        "num_envs",
        f"a multiple of the device count ({num_devices})",
    )
    need(
        cfg.batch_size % num_devices == 0,
        "batch_size",
        f"a multiple of the device count ({num_devices})",
    )
    a = cfg.actor_batch_size
    need(
        a is None or (a >= 1 and cfg.batch_size % a == 0 and a % num_devices == 0),
        "actor_batch_size",
        f"a divisor of --batch-size ({cfg.batch_size}) and a multiple of the device count "
        f"({num_devices})",
    )
    need(
        cfg.batch_size * cfg.num_envs < 2**31,
        "batch_size",
        f"below 2**31 / --num-envs ({(2**31 - 1) // cfg.num_envs}) (stratified sampling index)",
    )
    need(
        cfg.buffer_size >= cfg.num_envs,
        "buffer_size",
        f"at least --num-envs ({cfg.num_envs}) so every env has a slot",
    )
    need(
        cfg.batch_size <= cfg.buffer_size,
        "batch_size",
        f"at most --buffer-size ({cfg.buffer_size})",
    )
    need(0.0 <= cfg.gamma <= 1.0, "gamma", "a number in [0, 1]")
    need(0.0 < cfg.tau <= 1.0, "tau", "a number in (0, 1]")
    need(cfg.kappa > 0, "kappa", "a number > 0")
    need(cfg.init_alpha > 0, "init_alpha", "a number > 0")
    for f in ("exploration_noise", "target_noise", "target_noise_clip"):
        need(getattr(cfg, f) >= 0, f, "a number >= 0")
    for f in ("actor_lr", "critic_lr", "alpha_lr"):
        need(getattr(cfg, f) > 0, f, "a number > 0")
    need(cfg.max_grad_norm is None or cfg.max_grad_norm > 0, "max_grad_norm", "a number > 0")
    need(cfg.reward_scale > 0, "reward_scale", "a number > 0")
    need(
        all(h >= 1 for h in cfg.critic_hidden) and cfg.critic_hidden, "critic_hidden", "sizes >= 1"
    )
    need(all(h >= 1 for h in cfg.actor_hidden) and cfg.actor_hidden, "actor_hidden", "sizes >= 1")
    need(
        1 <= cfg.flow_encoder_layers <= len(cfg.actor_hidden),
        "flow_encoder_layers",
        f"an integer in [1, {len(cfg.actor_hidden)}] (the --actor-hidden layers)",
    )
    need(cfg.log_every > 0, "log_every", "an integer > 0")
    need(cfg.eval_every >= 0, "eval_every", "an integer >= 0")
    need(cfg.eval_episodes >= 0, "eval_episodes", "an integer >= 0")
    if cfg.eval_beside and (why := beside_obstacle(cfg, num_devices)):
        raise ConfigError(
            f"{flag('eval_beside')}: got True, but {why}; it needs deterministic evals to run "
            "on one device (--no-eval-beside: evals in their own program)"
        )
    need(run.max_minutes is None or run.max_minutes > 0, "max_minutes", "a number > 0")
    need(cfg.checkpoint_every >= 0, "checkpoint_every", "an integer >= 0")
    need(cfg.keep_checkpoints >= 1, "keep_checkpoints", "an integer >= 1")
    need(run.episodes is None or run.episodes >= 1, "episodes", "an integer >= 1")
    for f in ("eval_only", "checkpoint_step", "video", "variant"):
        on = getattr(run, f) not in (None, False)
        need(not on or run.restore is not None, f, "to be used with --restore RUN_DIR")
    for f in ("episodes", "json", "video", "variant"):
        on = getattr(run, f) not in (None, False)
        need(not on or run.eval_only, f, "to be used with --eval-only")
    need(
        not (run.compile_only and run.eval_only), "compile_only", "not to be used with --eval-only"
    )
    need(run.video is None or run.video.endswith(".mp4"), "video", "a path ending in .mp4")
    n_variants = len(sweep.variants(cfg))
    need(
        run.variant is None or 0 <= run.variant < n_variants,
        "variant",
        f"an index below the --sweep's {n_variants} variant(s)",
    )


def check_sweep(
    cfg: Config, env_names: tuple[str, ...], num_devices: int, visible_devices: int | None
) -> None:
    """--sweep: readable, of sweepable settings only, and every variant a valid config itself
    (its error names the flag and the variant)."""
    if not cfg.sweep:
        return
    try:
        variants = sweep.variants(cfg)
    except sweep.SweepError as e:
        raise ConfigError(f"--sweep: {e}") from None
    for v in variants:
        try:
            validate(sweep.variant_config(cfg, v), env_names, num_devices, visible_devices)
        except ConfigError as e:
            raise ConfigError(f"{e} (in the --sweep variant {sweep.label(v)})") from None


def check_networks(cfg: Config) -> None:
    """fpdrl and sac take the flow or the Gaussian actor and either critic (the ablations);
    every other algorithm only its own networks."""
    from fpdrl_mjx.algos import ABLATION_ACTORS, ABLATION_CRITICS
    from fpdrl_mjx.algos import ALGOS as TABLE

    algo = TABLE[cfg.algo]
    for field, own, ablations in (("actor", algo.actor, ABLATION_ACTORS),
                                  ("critic", algo.critic, ABLATION_CRITICS)):  # fmt: skip
        allowed = ablations if algo.ablations else (own,)
        if getattr(cfg, field) not in allowed:
            raise ConfigError(
                f"{flag(field)}: got {getattr(cfg, field)!r}, but --algo {cfg.algo} takes "
                + " or ".join(repr(a) for a in allowed)
            )
