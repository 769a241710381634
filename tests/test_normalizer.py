"""Running observation statistics against numpy over the concatenated batches."""

import jax.numpy as jnp
import numpy as np

from fpdrl_mjx import normalizer


def test_running_stats_equal_numpy_over_all_batches():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)).astype(np.float32) for n in (5, 1, 17, 8)]
    ns = normalizer.init(4)
    for b in batches:
        ns = normalizer.update(ns, jnp.asarray(b))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(np.asarray(ns.mean), allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ns.var), allx.var(0), rtol=1e-4)
    assert float(ns.count) == len(allx)


def test_weighted_rows_are_ignored():
    x = np.array([[1.0], [3.0], [1000.0]], np.float32)
    ns = normalizer.update(normalizer.init(1), jnp.asarray(x), jnp.array([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(np.asarray(ns.mean), [2.0])
    np.testing.assert_allclose(np.asarray(ns.var), [1.0])


def test_normalize_and_disabled():
    ns = normalizer.update(normalizer.init(1), jnp.array([[0.0], [2.0]]))
    np.testing.assert_allclose(np.asarray(normalizer.normalize(ns, jnp.array([[3.0]]))), [[2.0]])
    np.testing.assert_allclose(
        np.asarray(normalizer.normalize(ns, jnp.array([[3.0]]), False)), [[3.0]]
    )
