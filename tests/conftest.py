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
# passes: the same program, rounded differently in places) and with XLA:CPU's classic emitters
# instead of its MLIR fusion emitters, whose code is slower to build and, at -O0, ~15x slower to
# run (Hopper-v4's step: compile 17 s of CPU time against 24 s at -O0 alone and 32-40 s
# optimised; 100 steps 0.44 s against 6.4 s and 0.28 s). Tests whose time is in running (the
# learning runs) are marked `optimized` and compile as a user's run does; tests that compare two
# programs bit for bit are marked `bitwise` and keep the fusion emitters (the classic ones round
# two programs of the same maths differently where their fusions differ). Set per test before its
# fixtures (`pytest_runtest_setup`): in this process through JAX's config and its compile
# options, in the run.py processes a test starts through the environment. The `optimized` tests'
# programs get LLVM's -O1 instead of its default -O2 (XLA's HLO passes and emitters are a user's
# run's): they compile faster and run as fast, ~10% off the learning runs' time on a 2-core CPU
# (BENCHMARKS.md, the CPU section on the suite at LLVM -O1).
UNOPTIMIZED_ENV = "JAX_DISABLE_MOST_OPTIMIZATIONS"
CLASSIC_EMITTERS_OPTION = ("xla_cpu_use_fusion_emitters", False)
CLASSIC_EMITTERS_FLAG = "--{}={}".format(*CLASSIC_EMITTERS_OPTION).lower()  # the same, as a flag
OPTIMIZED_LLVM_LEVEL = 1
OPTIMIZED_LLVM_FLAG = f"--xla_backend_optimization_level={OPTIMIZED_LLVM_LEVEL}"
BASE_XLA_FLAGS = os.environ.get("XLA_FLAGS", "")
_classic_emitters = False  # this test's programs use the classic emitters
_optimized = False  # this test's programs are optimised (LLVM at OPTIMIZED_LLVM_LEVEL)
warnings.filterwarnings("ignore", message=".*Brax System, piplines and environments.*")


def _compile_options_follow_the_test() -> None:
    """XLA reads XLA_FLAGS once per process, so this process's programs get the emitters' option
    through JAX's compile options instead: wrap the function that builds them. XLA_FLAGS is read
    here first, as it was given (a trivial compile), so the per-test value set for the run.py
    processes never reaches this one."""
    import jax
    from jax._src import compiler

    jax.jit(lambda x: x + 1)(0)
    build = getattr(compiler, "get_compile_options", None)
    if build is None or not hasattr(build(1, 1), "env_option_overrides"):
        return  # another JAX: the tests compile with the fusion emitters (slower, same checks)

    def get_compile_options(*args, **kwargs):
        options = build(*args, **kwargs)
        if _classic_emitters:
            options.env_option_overrides = [*options.env_option_overrides, CLASSIC_EMITTERS_OPTION]
        if _optimized:
            debug = options.executable_build_options.debug_options
            debug.xla_backend_optimization_level = OPTIMIZED_LLVM_LEVEL
        return options

    compiler.get_compile_options = get_compile_options


_compile_options_follow_the_test()


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    import jax

    global _classic_emitters, _optimized
    fast_compile = item.get_closest_marker("optimized") is None
    _classic_emitters = fast_compile and item.get_closest_marker("bitwise") is None
    _optimized = not fast_compile
    os.environ[UNOPTIMIZED_ENV] = "1" if fast_compile else "0"
    flags = BASE_XLA_FLAGS
    if _classic_emitters:
        flags = f"{flags} {CLASSIC_EMITTERS_FLAG}"
    elif _optimized:
        flags = f"{flags} {OPTIMIZED_LLVM_FLAG}"
    os.environ["XLA_FLAGS"] = flags.strip()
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
