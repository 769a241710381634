"""Shared test settings: CPU only, float32, quiet Brax warnings."""

import atexit
import os
import shutil
import tempfile
import warnings

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
# run.py's default compilation cache (--compile-cache auto) goes here, not to ~/.cache: one
# folder per test process, shared with the run.py processes the tests start
if "FPDRL_MJX_CACHE" not in os.environ:
    os.environ["FPDRL_MJX_CACHE"] = tempfile.mkdtemp(prefix="fpdrl-mjx-test-cache-")
    atexit.register(shutil.rmtree, os.environ["FPDRL_MJX_CACHE"], ignore_errors=True)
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


@pytest.fixture(autouse=True)
def _restore_compile_cache():
    """An in-process `cli.main` points JAX's compilation cache at a folder for the rest of the
    process; put back what the test found, so no other test compiles through it unasked."""
    import jax

    names = ("jax_compilation_cache_dir", "jax_compilation_cache_max_size")
    before = {n: getattr(jax.config, n) for n in names}
    yield
    if any(getattr(jax.config, n) != v for n, v in before.items()):
        from jax.experimental.compilation_cache import compilation_cache as cc

        for n, v in before.items():
            jax.config.update(n, v)
        cc.reset_cache()
