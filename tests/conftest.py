"""Shared test settings: CPU only, float32, quiet Brax warnings."""

import os
import warnings

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
warnings.filterwarnings("ignore", message=".*Brax System, piplines and environments.*")


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    """A persistent compilation cache for a test module (and its subprocesses); undone after.

    Modules that run the same programs many times (train, seeds) opt in with
    `pytestmark = pytest.mark.usefixtures("jax_cache")`."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    path = tmp_path_factory.mktemp("jax-cache")
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    old = {n: getattr(jax.config, n) for n in names}
    cc.reset_cache()
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    yield path
    for n, v in old.items():
        jax.config.update(n, v)
    cc.reset_cache()
