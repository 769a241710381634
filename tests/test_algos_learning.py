"""Each baseline learns the CPU smoke task: `--preset smoke --algo A` on inverted_pendulum for
3200 env steps, against the uniform random actions of its first chunk (before learning starts).

An untrained Gaussian or deterministic actor's mode already scores ~58 here (its random init
happens to hold the pole a while), so the reference is random actions, not the untrained eval.
Measured on this CPU (seed 0, evals every 400 steps; the random actions' return 6.2):
td3 (its overrides below) 42.0 ... 41.8, 56.2; dsac-t 5.0 ... 163.0, 141.0; sac-flow and dacer
above 45 by 2400 steps."""

import dataclasses

import numpy as np
import pytest

from fpdrl_mjx import train
from fpdrl_mjx.algos import ALGOS, defaults
from fpdrl_mjx.config import Config
from fpdrl_mjx.presets import preset_for

BASELINES = [a for a in ALGOS if a not in ("fpdrl", "sac")]
# TD3 at the smoke preset's 500 random steps saturates its tanh actor within ~300 updates (eval
# 2.0, the actor's gradient ~1e-3) and recovers only slowly; its paper starts after 25k random
# steps. A longer warm-up and a slower actor keep it on the smoke task's budget.
OVERRIDES = {"td3": {"learning_starts": 1000, "actor_lr": 1e-4}}
pytestmark = pytest.mark.optimized  # training runs: their time is in running (conftest.py)


@pytest.mark.slow
@pytest.mark.parametrize("algo", BASELINES)
def test_learns_inverted_pendulum(algo, tmp_path):
    smoke = preset_for("inverted_pendulum", "smoke")
    cfg = dataclasses.replace(
        Config(),
        **{**smoke, "total_steps": 3200, **defaults(algo), **OVERRIDES.get(algo, {})},
        env="inverted_pendulum",
        preset="smoke",
        run_dir=str(tmp_path / "ip"),
    )
    r = train.train(cfg, quiet=True)
    random_return = r.records[0]["train_return"]  # the first chunk: uniform random actions
    evals = [rec["eval_return"] for rec in r.records]
    learned = float(np.mean(evals[-2:]))
    assert random_return < 10 and learned >= max(5 * random_return, 30), (random_return, evals)
    assert all(rec["finite"] == 1.0 for rec in r.records)
