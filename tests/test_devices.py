"""Data parallel over devices: 4 (forced host) devices take the same steps as 1, with seeds
vmapped inside, a zero-size physics leaf (as MJX has) and a checkpoint resumed on 2.

The device count of a JAX process is fixed when its backend starts, so the runs happen in a
subprocess started with XLA_FLAGS=--xla_force_host_platform_device_count=4 (this file run as a
script); it writes what it measured as JSON, and the assertions are made here.
"""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

HERE = Path(__file__).resolve().parent


def _cfg(tmp: Path, name: str, **kw):
    from test_loop import tiny

    # The Gaussian actor: what is split over devices (envs, buffer, batch rows, each row's noise
    # from its own key, the gradients' all-reduce) is the same for every actor, and its programs
    # compile in a fraction of the flow's (the flow's rows: test_flow, test_sacflow).
    base = tiny(
        num_envs=8, batch_size=32, total_steps=512, log_every=128, eval_every=0, eval_episodes=0,
        actor="gaussian",
    )  # fmt: skip
    return dataclasses.replace(base, run_dir=str(tmp / name), **kw)


def _learner(state) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(state.learner)]


def _max_diff(a, b) -> float:
    pairs = zip(_learner(a), _learner(b), strict=True)
    return max(float(np.max(np.abs(x - y))) for x, y in pairs)


def _replicas_identical(state) -> bool:
    """Every replicated leaf holds bit-identical copies on all of its devices."""
    for leaf in jax.tree.leaves((state.learner, state.obs_norm)):
        shards = [np.asarray(s.data) for s in leaf.addressable_shards]
        if len(shards) > 1 and not all(np.array_equal(shards[0], s) for s in shards[1:]):
            return False
    return True


class PointWithEmptyLeaf:
    """The point env with a zero-size leaf [N, 0] in its physics state, as MJX data has (`act`
    of a model without activations): sharded over the envs, skipped by checkpoints, restored as
    zeros. The numbers are the point env's."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def _wrap(self, s):
        n = s.obs.shape[0]
        empty = lambda: jnp.zeros((n, 0), jnp.float32)  # noqa: E731
        return s.replace(physics=(s.physics, empty()), next_physics=(s.next_physics, empty()))

    def reset(self, key, num_envs):
        return self._wrap(self._env.reset(key, num_envs))

    def step(self, state, action):
        inner = state.replace(physics=state.physics[0], next_physics=state.next_physics[0])
        return self._wrap(self._env.step(inner, action))


def _child(tmp: Path) -> dict:
    import envs
    from fpdrl_mjx import train
    from fpdrl_mjx.config import RunControl

    assert len(jax.devices()) == 4, jax.devices()
    make = envs.make
    envs.make = lambda *a, **k: PointWithEmptyLeaf(make(*a, **k))  # every run below
    out: dict = {}
    one = train.train(_cfg(tmp, "d1", num_devices=1), quiet=True)
    # 2 seeds on 4 devices: seed 0 is the single-device, single-seed run
    four = train.train(_cfg(tmp, "d4", num_devices=4, num_seeds=2), quiet=True)
    first = jax.tree.map(lambda x: np.asarray(x)[0], four.state)
    out["param_max_diff"] = _max_diff(one.state, first)
    out["env_obs_max_diff"] = float(
        np.max(np.abs(np.asarray(one.state.env.obs) - np.asarray(first.env.obs)))
    )
    seed0 = [r for r in four.records if r["seed"] == _cfg(tmp, "d1").seed]
    out["metrics"] = {
        k: [[r[k] for r in one.records], [r[k] for r in seed0]]
        for k in ("critic_loss", "alpha", "train_return", "q_mean", "episodes")
    }
    out["seeds_differ"] = not np.allclose(
        np.asarray(jax.tree.leaves(four.state.learner.actor)[0])[0],
        np.asarray(jax.tree.leaves(four.state.learner.actor)[0])[1],
    )
    out["buffer_sharding_devices"] = len(four.state.buffer.data.obs.sharding.device_set)
    out["empty_leaf"] = list(four.state.env.physics[1].shape)
    out["empty_leaf_devices"] = len(four.state.env.physics[1].sharding.device_set)
    out["replicated"] = _replicas_identical(four.state)

    # Checkpoint written on 4 devices, resumed on 2: the same as running on without a stop.
    part = train.train(_cfg(tmp, "ck", num_devices=4, num_seeds=2), quiet=True,
                       stop_after_chunks=2)  # fmt: skip
    assert part.interrupted
    resumed = train.train(
        _cfg(tmp, "ck", num_devices=2, num_seeds=2), RunControl(restore=str(tmp / "ck")),
        quiet=True,
    )  # fmt: skip
    out["resume_devices"] = len(resumed.state.buffer.data.obs.sharding.device_set)
    out["resume_param_max_diff"] = _max_diff(resumed.state, four.state)
    out["resume_empty_leaf"] = list(resumed.state.env.physics[1].shape)
    return out


@pytest.fixture(scope="module")
def measured(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("devices")
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    env["JAX_PLATFORMS"] = "cpu"
    # The 4-device program recurs (the run to checkpoint): compile it once.
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp / "jax-cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(HERE.parent), env.get("PYTHONPATH", "")])
    r = subprocess.run(
        [sys.executable, __file__, str(tmp)], env=env, capture_output=True, text=True, timeout=900
    )
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((tmp / "result.json").read_text())
    print({k: v for k, v in result.items() if k != "metrics"})  # shown with pytest -s
    return result


def test_four_devices_match_one(measured):
    # Same global batch, same random draws: float drift only (sums split over devices).
    assert measured["param_max_diff"] < 2e-4, measured["param_max_diff"]
    assert measured["env_obs_max_diff"] < 1e-3
    one, four = measured["metrics"]["critic_loss"]
    assert len(one) == len(four) == 4
    np.testing.assert_allclose(four, one, rtol=1e-3, atol=1e-4)
    for k in ("alpha", "q_mean", "train_return", "episodes"):
        a, b = measured["metrics"][k]
        np.testing.assert_allclose(np.asarray(b, float), np.asarray(a, float), rtol=1e-3, atol=1e-3)


def test_seeds_and_devices_compose(measured):
    assert measured["seeds_differ"]  # and seed 0 is the single run (above)


def test_envs_and_buffer_are_split_and_params_replicated(measured):
    assert measured["buffer_sharding_devices"] == 4
    assert measured["empty_leaf"] == [2, 8, 0] and measured["empty_leaf_devices"] == 4
    assert measured["replicated"]


def test_checkpoint_from_four_devices_resumes_on_two(measured):
    assert measured["resume_devices"] == 2
    assert measured["resume_param_max_diff"] < 2e-4
    assert measured["resume_empty_leaf"] == [2, 8, 0]


if __name__ == "__main__":
    tmp_dir = Path(sys.argv[1])
    result = _child(tmp_dir)
    (tmp_dir / "result.json").write_text(json.dumps(result))
