"""Each baseline learns to balance a pole: `--env cartpole --algo A` (the pure-JAX cart-pole at
the smoke scale: 8 envs, batch 64, 8 updates per step) for 3200 env steps (DACER: 2000, SAC-Flow:
2400, their updates being the slowest here), against the uniform random actions of its first
chunk (before learning starts).

The learner is what is tested; the pure-JAX task compiles in seconds where the MJX
inverted_pendulum took ~50 s per run (FP-DRL's own learning test, tests/test_train.py, stays on
the MJX task). An untrained Gaussian or deterministic actor's mode already holds the pole ~30-60
steps (its random init), so the reference is random actions, not the untrained eval. Measured on
this CPU as the suite compiles them (seed 0, evals every 400 steps; the random actions' return
7.2): td3 (its overrides below) 32.0, 32.8, 21.2, 31.2, 30.2, 42.2, 55.5, 65.8; dsac-t 32.0, 6.8,
6.5, 7.5, 84.0, 39.0, 48.8, 62.0; sac-flow 9.5, 3.8, 50.8, 67.8, 207.2, 222.0 (and on to 3200:
240.5, 84.0); dacer 3.2, 42.8, 34.0, 113.5, 146.5 (and on to 3200: 90.8, 73.0, 77.8)."""

import dataclasses

import numpy as np
import pytest

from fpdrl_mjx import train
from fpdrl_mjx.algos import ALGOS, defaults
from fpdrl_mjx.config import Config
from fpdrl_mjx.presets import preset_for

BASELINES = [a for a in ALGOS if a not in ("fpdrl", "sac")]
# TD3 after the smoke scale's 500 random steps saturates its tanh actor within ~300 updates (on
# inverted_pendulum: eval 2.0, the actor's gradient ~1e-3) and recovers only slowly; its paper
# starts after 25k random steps. A longer warm-up and a slower actor keep it on this budget.
OVERRIDES = {
    "td3": {"learning_starts": 1000, "actor_lr": 1e-4},
    "dacer": {"total_steps": 2000},
    "sac-flow": {"total_steps": 2400},
}
pytestmark = pytest.mark.optimized  # training runs: their time is in running (conftest.py)


@pytest.mark.slow
@pytest.mark.parametrize("algo", BASELINES)
def test_learns_cartpole(algo, tmp_path):
    preset = preset_for("cartpole", None)
    cfg = dataclasses.replace(
        Config(),
        **{**preset, "total_steps": 3200, **defaults(algo), **OVERRIDES.get(algo, {})},
        env="cartpole",
        run_dir=str(tmp_path / "cartpole"),
    )
    r = train.train(cfg, quiet=True)
    random_return = r.records[0]["train_return"]  # the first chunk: uniform random actions
    evals = [rec["eval_return"] for rec in r.records]
    learned = float(np.mean(evals[-2:]))
    assert random_return < 10 and learned >= max(5 * random_return, 30), (random_return, evals)
    assert all(rec["finite"] == 1.0 for rec in r.records)
