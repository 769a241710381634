"""Shared test settings: CPU only, float32, quiet Brax warnings."""

import atexit
import os
import shutil
import tempfile
import warnings

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
# One persistent compilation cache for the whole session: both xdist workers, the tests'
# in-process runs and the run.py processes they start (JAX reads these at start-up; run.py's
# --compile-cache auto keeps a folder JAX already has). Programs that recur across modules (the
# tiny configs of test_loop, test_train, test_sweep, ...) compile once. Keyed by the pytest
# process that started the workers (or this one); that process removes it at exit.
_MASTER = os.getppid() if "PYTEST_XDIST_WORKER" in os.environ else os.getpid()
SESSION_CACHE = os.path.join(tempfile.gettempdir(), f"fpdrl-mjx-test-jax-cache-{_MASTER}")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = SESSION_CACHE
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    if _MASTER == os.getpid():
        atexit.register(shutil.rmtree, SESSION_CACHE, ignore_errors=True)
os.environ.setdefault("FPDRL_MJX_CACHE", SESSION_CACHE)
# Most tests spend their time in XLA compiling small programs that then run for a fraction of a
# second, so they compile with JAX's `jax_disable_most_optimizations` (LLVM at -O0, no expensive
# passes: the same program, rounded differently in places; ~1.6x quicker to compile, 2-3x slower
# to run). Tests whose time is in running (the learning runs; MJX physics stepped hundreds of
# times) are marked `optimized` and compile as a user's run does. Set per test before its
# fixtures (`pytest_runtest_setup`), in this process and, through the environment, in the run.py
# processes a test starts.
UNOPTIMIZED_ENV = "JAX_DISABLE_MOST_OPTIMIZATIONS"
warnings.filterwarnings("ignore", message=".*Brax System, piplines and environments.*")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    import jax

    fast_compile = item.get_closest_marker("optimized") is None
    os.environ[UNOPTIMIZED_ENV] = "1" if fast_compile else "0"
    jax.config.update("jax_disable_most_optimizations", fast_compile)


def pytest_collection_modifyitems(items):
    """`make test` spreads the tests over the workers one by one (`--dist loadgroup`), but the
    tests that share a module-scoped fixture (a training run, a compiled env) stay on one worker,
    in one group per file, so that fixture is built once."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d[-1].scope == "module" for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.path.stem))


@pytest.fixture(scope="session")
def jax_cache():
    """The session's compilation cache folder (for the run.py processes a test starts)."""
    from pathlib import Path

    return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])


@pytest.fixture
def private_jax_cache(tmp_path_factory):
    """A compilation cache of this test's own (to see what it adds), the session's after."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    path = tmp_path_factory.mktemp("jax-cache")
    old = jax.config.jax_compilation_cache_dir
    cc.reset_cache()
    jax.config.update("jax_compilation_cache_dir", str(path))
    yield path
    jax.config.update("jax_compilation_cache_dir", old)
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
