"""The typed, frozen training config (`Config`) and what a process does with it (`RunControl`).

Both are read by tyro: every field's docstring is its `--help` text. Derived values (iterations
per chunk, per-env buffer capacity, target entropy) are functions of the config, never written
back into it. `fpdrl_mjx.validate` checks every flag before anything compiles; `ConfigError`
carries a one-line message that `run.py` prints before exiting with status 2.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import tyro

ALGOS = ("fpdrl", "sac", "td3", "dsac-t", "sac-flow", "dacer")
ACTORS = ("flow", "gaussian", "deterministic", "sacflow", "diffusion")
SACFLOW_VELOCITIES = ("transformer", "gru")
CRITICS = ("quantile", "mean", "gaussian")
TRACES = ("auto", "exact", "hutchinson", "hutchinson2", "logdet")
ACTOR_LOG_PROBS = ("trace", "exact")
MATMUL_DTYPES = ("float32", "bfloat16")


class ConfigError(ValueError):
    """A bad flag value; the message is one line that names the flag and the allowed values."""


@dataclass(frozen=True)
class Config:
    """Train FP-DRL (flow actor + quantile critic, SAC-style) or its ablations on MJX tasks."""

    # --- what to train ---
    env: str = "ant"
    """Task name: ant, halfcheetah, hopper, humanoid, inverted_pendulum, reacher, walker2d
    (Brax's); Ant-v4, HalfCheetah-v4, Hopper-v4, Humanoid-v4, InvertedPendulum-v4, Reacher-v4,
    Walker2d-v4 (gymnasium's v4 definitions); dmc/CheetahRun, dmc/WalkerRun, ... (MuJoCo
    Playground's DM Control suite, 25 tasks); the toy tasks point, multimodal."""
    preset: str | None = None
    """Settings preset (defaults to the env's own preset); any flag given overrides it."""
    algo: Literal["fpdrl", "sac", "td3", "dsac-t", "sac-flow", "dacer"] = "fpdrl"
    """Algorithm: fpdrl (flow actor, quantile critic, SAC's temperature), sac, td3, dsac-t,
    sac-flow, dacer (fpdrl_mjx/algos). It sets --actor, --critic and its own defaults (td3, dsac-t:
    --policy-delay 2; dacer: 2, --init-alpha 3, --alpha-lr 3e-2)."""
    actor: Literal["flow", "gaussian", "deterministic", "sacflow", "diffusion"] = "flow"
    """Policy: 'flow' (FP-DRL's flow-matching policy), 'gaussian' (tanh-Gaussian: sac, dsac-t),
    'deterministic' (td3), 'sacflow' (sac-flow), 'diffusion' (dacer). fpdrl and sac take flow
    or gaussian (the ablations); default the --algo's own."""
    critic: Literal["quantile", "mean", "gaussian"] = "quantile"
    """Critic: 'quantile' (distributional, N quantiles), 'mean' (scalar twin Q: sac, td3) or
    'gaussian' (mean and std: dsac-t, dacer). fpdrl and sac take quantile or mean; default the
    --algo's own."""
    physics: Literal["auto", "jax", "warp"] = "auto"
    """MJX implementation that steps the MuJoCo tasks: 'jax' (MJX's JAX code, Brax's pipeline),
    'warp' (MuJoCo Warp kernels; needs warp-lang: pip install -e '.[warp]'), or 'auto': warp
    on a GPU where warp-lang is installed and finds CUDA, else jax. config.json records the
    one used."""
    seed: int = 0
    """Random seed: networks, env resets, exploration and minibatches all derive from it."""
    num_seeds: int = 1
    """Independent agents trained at once in one program (vmap), seeds seed..seed+N-1; each
    equals the single-seed run of its seed. Metrics carry a 'seed' key."""
    sweep: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """NAME=V1,V2,...: train a variant of this config for each value at once, in one compiled
    program (repeatable: several form their grid, times --num-seeds); each variant x seed equals
    its single run. Sweepable (settings that change no array's shape): actor_lr, critic_lr,
    alpha_lr, gamma, tau, init_alpha, target_entropy, reward_scale, kappa, policy_delay.
    Metrics carry a 'variant' key (the swept values)."""

    # --- scale ---
    num_envs: int = 2048
    """Simulations stepped in parallel (all devices together)."""
    num_devices: int | None = None
    """Devices to shard the envs, replay buffer and batches over (data parallel, gradients
    averaged); default all visible. Results do not depend on it beyond float rounding."""
    total_steps: int = 10_223_616
    """Environment steps to train for, summed over all envs (rounded up to a whole number of
    vectorised steps of --num-envs); the last chunk is shorter where the run ends inside one."""
    episode_length: int = 1000
    """Time limit per episode; reaching it truncates (bootstrapped), it does not terminate."""

    # --- replay and updates ---
    buffer_size: int = 4_194_304
    """Replay capacity in transitions, split evenly over the envs."""
    batch_size: int = 8192
    """Minibatch size of each gradient update (all devices together)."""
    actor_batch_size: int | None = None
    """Rows of each batch the actor and temperature step on (every batch_size/this-th row, so
    spread over the whole batch); default all. Fewer rows: fewer passes through the flow per
    critic update. Must divide --batch-size."""
    learning_starts: int = 65_536
    """Env steps of uniform random actions before learning starts."""
    updates_per_step: int = 8
    """Gradient updates after each vectorised env step (G)."""
    policy_delay: int = 1
    """Actor and temperature are updated every this many critic updates."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """EMA rate of the target critics."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before learning (returns are logged unscaled)."""
    normalize_obs: bool = True
    """Running mean/std observation normalisation."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log-alpha."""
    init_alpha: float = 1.0
    """Initial temperature (SAC's and Brax's start; see BENCHMARKS.md for 0.1 against 1.0)."""
    target_entropy: float | None = None
    """Target entropy of the temperature tuning; default -|A|."""
    max_grad_norm: float | None = None
    """Clip each network's gradient to this global norm (off when unset)."""
    exploration_noise: float = 0.1
    """td3: std of the Gaussian noise added to the actor's actions while collecting; dacer:
    lambda of its noise lambda * alpha * N(0, I)."""
    target_noise: float = 0.2
    """td3: std of the target policy smoothing noise."""
    target_noise_clip: float = 0.5
    """td3: the smoothing noise is clipped to +- this."""
    entropy_every: int = 10_000
    """dacer: updates between its mixture entropy estimates (each one temperature step)."""
    entropy_samples: int = 200
    """dacer: actions sampled a state for the mixture entropy estimate."""

    # --- networks ---
    flow_steps: int = 4
    """Euler steps K of the flow policy."""
    diffusion_steps: int = 20
    """dacer: reverse diffusion steps of its policy."""
    sacflow_velocity: Literal["transformer", "gru"] = "transformer"
    """sac-flow: its velocity, Flow-T (transformer) or Flow-G (gru); its steps, width, blocks
    and heads are --flow-steps, --d-model, --num-layers, --num-heads."""
    d_model: int = 64
    """Width of the velocity Transformer."""
    num_layers: int = 2
    """Transformer blocks of the velocity field."""
    num_heads: int = 4
    """Attention heads (must divide d_model)."""
    trace: Literal["auto", "exact", "hutchinson", "hutchinson2", "logdet"] = "auto"
    """log-prob of the flow: exact Jacobian trace, Hutchinson estimate, hutchinson2 (Hutchinson
    less ||dt J||_F^2 / 2 from the same probes: the second-order term, which stops the actor
    buying entropy with expansions), exact log-det of each Euler step, or auto (the paper's:
    exact up to --auto-exact-max-dim action dims, Hutchinson above)."""
    actor_log_prob: Literal["trace", "exact"] = "trace"
    """log pi of the actor's and the temperature's losses (a flow actor): trace (--trace's) or
    exact (the sampler's own density, as --trace logdet, on the actor's rows only; the critic's
    target keeps --trace's): the exact density where the actor could game the estimate."""
    hutchinson_probes: int = 1
    """Rademacher probes per Euler step for the Hutchinson traces (hutchinson, hutchinson2)."""
    auto_exact_max_dim: int = 6
    """Largest action dimension for which trace=auto computes the exact trace."""
    num_quantiles: int = 32
    """Quantiles N of each distributional critic."""
    kappa: float = 1.0
    """Huber threshold of the quantile loss."""
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer sizes of each critic."""
    critic_layer_norm: bool = False
    """LayerNorm after each of the critics' hidden layers (before the ReLU), as the critics of
    FastTD3 and FastSAC have; off in the paper's."""
    actor_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the Gaussian, deterministic and diffusion actors; the flow actors'
    state encoders take the first --flow-encoder-layers of them."""
    flow_encoder_layers: int = 1
    """Hidden layers of the flow actor's state encoder (obs -> state token): the first this many
    of --actor-hidden (2: the Gaussian actor's whole MLP)."""
    matmul_dtype: Literal["float32", "bfloat16"] = "float32"
    """Dtype of the networks' matmuls; parameters, optimiser state, norms, losses and the
    log-density stay float32 (bfloat16 is meant for GPU tensor cores; costs in BENCHMARKS.md)."""

    # --- logging, eval, checkpoints ---
    log_every: int = 262_144
    """Env steps per compiled chunk; progress and metrics are written after each chunk."""
    eval_every: int = 2_097_152
    """Env steps between evaluations (0: only at the end); evaluations happen between chunks,
    so one more often than --log-every comes at every chunk's end."""
    eval_episodes: int = 10
    """Episodes per evaluation, run in parallel on fresh envs (0: never evaluate)."""
    eval_deterministic: bool = True
    """Evaluate the policy's mode (flow from a0 = 0, Gaussian mean) instead of samples."""
    eval_beside: bool = False
    """Step the evals' envs in the training's own env steps (one physics batch, each eval on a
    frozen copy of the policy) instead of in a program of their own while training waits; an
    eval's record comes once its episodes end. One device, deterministic evals. The
    locomotion presets turn it on where the run can take it."""
    run_dir: str | None = None
    """Output folder (default runs/<env>-<actor>-<critic>-<seed>-<timestamp>)."""
    checkpoint_every: int = 4_194_304
    """Env steps between checkpoints (0: only at the end and on SIGINT/SIGTERM); saved between
    chunks, so one more often than --log-every comes at every chunk's end."""
    keep_checkpoints: int = 3
    """How many of the newest checkpoints to keep."""
    checkpoint_buffer: bool = True
    """Save the replay buffer in checkpoints (--no-checkpoint-buffer: smaller, resume refills)."""

    deterministic: bool = False
    """Deterministic GPU kernels (XLA --xla_gpu_deterministic_ops): same seed, same run on a
    GPU too, at some speed cost. CPU runs are deterministic without it."""

    # --- derived values (functions, never stored) ---
    def buffer_per_env(self) -> int:
        return self.buffer_size // self.num_envs

    def total_iters(self) -> int:
        """Vectorised env steps of the whole run (total_steps rounded up to whole ones)."""
        return math.ceil(self.total_steps / self.num_envs)

    def iters_per_chunk(self) -> int:
        """Vectorised steps of a chunk: log_every's worth, never more than the run."""
        return min(max(1, self.log_every // self.num_envs), self.total_iters())

    def steps_per_chunk(self) -> int:
        return self.iters_per_chunk() * self.num_envs

    def num_chunks(self) -> int:
        return math.ceil(self.total_iters() / self.iters_per_chunk())

    def iters_between_evals(self) -> int:
        """Vectorised steps from one eval to the next (evals come at chunk ends)."""
        chunk = self.iters_per_chunk()
        return chunk * max(1, math.ceil(self.eval_every / self.num_envs / chunk))

    def has_evals(self) -> bool:
        """Evals during the run (--eval-episodes and --eval-every above 0)."""
        return self.eval_episodes > 0 and self.eval_every > 0

    def eval_slots(self) -> int:
        """--eval-beside: the evals the state steps at once (0: evals in their own program)."""
        if not (self.eval_beside and self.has_evals()):
            return 0
        from fpdrl_mjx.beside import num_slots

        return num_slots(self.episode_length, self.iters_between_evals())

    def num_members(self) -> int:
        """Agents trained at once: sweep variants x seeds."""
        from fpdrl_mjx.sweep import variants

        return len(variants(self)) * self.num_seeds

    def learning_starts_iters(self) -> int:
        return math.ceil(self.learning_starts / self.num_envs)

    def target_entropy_for(self, action_size: int) -> float:
        """--target-entropy, by default -|A| (DACER's own: -0.9 |A|)."""
        if self.target_entropy is not None:
            return self.target_entropy
        return -(0.9 if self.algo == "dacer" else 1.0) * float(action_size)

    def to_dict(self) -> dict[str, Any]:
        """The training config, as saved in config.json and beside checkpoints."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k != "version"}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"saved config has unknown fields {unknown}")
        d = dict(d)
        d.setdefault("physics", "jax")  # saved before the choice existed: MJX's JAX code ran
        d.setdefault("algo", "fpdrl")  # saved before --algo: fpdrl or one of its ablations
        for k in ("critic_hidden", "actor_hidden", "sweep"):
            if k in d and d[k] is not None:
                d[k] = tuple(d[k])
        return cls(**d)


@dataclass(frozen=True)
class RunControl:
    """What this process does with the config: train, resume, evaluate, or only compile.
    Never saved with the run: a resume may set these afresh."""

    max_minutes: float | None = None
    """Stop this many minutes after the run's setup began, tracing, init and compile included
    (the first chunk to end past it is the last: evaluate, checkpoint, exit 0); resumable."""
    restore: str | None = None
    """Continue the run in this RUN_DIR from its newest checkpoint, with its saved config."""
    eval_only: bool = False
    """With --restore: evaluate the saved policy on fresh envs instead of training."""
    episodes: int | None = None
    """With --eval-only: episodes to run (default --eval-episodes)."""
    checkpoint_step: int | None = None
    """With --restore: use the checkpoint of this env step instead of the newest."""
    variant: int | None = None
    """With --eval-only on a --sweep run: evaluate this variant (0-based, in the grid's order)
    only."""
    json: bool = False
    """With --eval-only: print the result as one JSON object."""
    video: str | None = None
    """With --eval-only: render one episode of the policy to this .mp4 file."""
    compile_only: bool = False
    """Compile the training (and eval) programs into the compilation cache, then exit: nothing
    is written to a run dir and no memory is taken for the state; a later run of the same
    config (on the same kind of device) then loads them instead of compiling."""
    compile_cache: str = "auto"
    """JAX's persistent compilation cache (run.py): a later run of the same program loads it
    instead of compiling it. auto: $JAX_COMPILATION_CACHE_DIR if set, else
    $FPDRL_MJX_CACHE/xla, else ~/.cache/fpdrl_mjx/xla; off: no cache; else the folder."""


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")
