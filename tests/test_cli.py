"""The command line: bad input is refused before anything compiles or is written, with exit status
2 and one line on stderr naming the flag; --help; the resume rules of --restore."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import pytest
from test_loop import Run, tiny

import envs
from fpdrl_mjx import __version__, cli
from fpdrl_mjx.checkpoint import Checkpointer
from fpdrl_mjx.config import Config, ConfigError
from fpdrl_mjx.presets import PRESETS
from fpdrl_mjx.validate import validate


def error_line(capsys) -> str:
    """The one line on stderr, which starts with 'error:'; nothing else, no traceback."""
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), cap.err
    assert "Traceback" not in cap.out
    return lines[0]


def snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------- flags

FLAG_ERRORS = {
    "unknown-env": (["--env", "nope"], "--env"),
    "num-envs-0": (["--num-envs", "0"], "--num-envs"),
    "num-envs-negative": (["--num-envs", "-1"], "--num-envs"),
    "batch-size-0": (["--batch-size", "0"], "--batch-size"),
    "batch-over-buffer": (["--buffer-size", "1024", "--batch-size", "2048"], "--batch-size"),
    "learning-starts-over-total": (
        ["--total-steps", "1000", "--learning-starts", "2000"],
        "--learning-starts",
    ),
    "flow-steps-0": (["--flow-steps", "0"], "--flow-steps"),
    "flow-encoder-deeper-than-actor-hidden": (
        ["--flow-encoder-layers", "3"],
        "--flow-encoder-layers",
    ),
    "num-quantiles-0": (["--num-quantiles", "0"], "--num-quantiles"),
    "exact-log-prob-without-a-flow": (
        ["--actor", "gaussian", "--actor-log-prob", "exact"],
        "--actor-log-prob",
    ),
    "heads-not-dividing-d-model": (["--d-model", "16", "--num-heads", "3"], "--num-heads"),
    "restore-missing": (["--restore", "missing"], "--restore"),
    "eval-only-without-restore": (["--eval-only"], "--eval-only"),
    "more-devices-than-visible": (["--num-devices", "64"], "--num-devices"),
    "num-devices-0": (["--num-devices", "0"], "--num-devices"),
    "eval-beside-sampled": (["--eval-beside", "--no-eval-deterministic"], "--eval-beside"),
    "eval-beside-without-evals": (["--eval-beside", "--eval-episodes", "0"], "--eval-beside"),
    "compile-only-without-a-cache": (
        ["--compile-only", "--compile-cache", "off"],
        "--compile-only",
    ),
}


@pytest.mark.parametrize("argv,name", FLAG_ERRORS.values(), ids=FLAG_ERRORS.keys())
def test_bad_flag_is_refused_and_nothing_is_written(argv, name, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # where the default run dir (runs/...) would appear
    argv = argv if argv[0] == "--env" else ["--env", "point", *argv]
    assert cli.main(argv) == cli.EXIT_BAD_INPUT == 2
    line = error_line(capsys)
    assert line.startswith(f"error: {name}:"), line
    if name == "--env":
        assert all(n in line for n in envs.names()), line  # lists the valid names
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv,name",
    [(["--actor", "foo"], "--actor"), (["--critic", "foo"], "--critic")],
    ids=["actor", "critic"],
)
def test_unknown_choice_is_tyros_parse_error(argv, name, tmp_path, monkeypatch, capsys):
    """tyro's own errors (a short box naming the flag and the choices) exit with status 2."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", "point", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert name in err and "'foo'" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) <= 8, err
    assert list(tmp_path.iterdir()) == []


def test_unwritable_run_dir(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file").write_text("")
    assert cli.main(["--env", "point", "--run-dir", "file/run"]) == 2
    line = error_line(capsys)
    assert line.startswith("error: --run-dir: cannot write to") and "file/run" in line, line
    assert [p.name for p in tmp_path.iterdir()] == ["file"]


def test_num_envs_must_split_over_the_devices():
    names = envs.names()
    validate(tiny(num_envs=6), names)  # one device
    with pytest.raises(ConfigError, match=r"^--num-envs: got 6, .*device count \(4\)"):
        validate(tiny(num_envs=6), names, num_devices=4)
    validate(tiny(num_envs=8), names, num_devices=4)
    with pytest.raises(ConfigError, match=r"^--batch-size: got 30, .*device count \(4\)"):
        validate(tiny(num_envs=8, batch_size=30), names, num_devices=4)
    with pytest.raises(ConfigError, match=r"^--eval-beside: got True, but it runs on 4 devices"):
        validate(tiny(num_envs=8, eval_beside=True), names, num_devices=4)


def test_eval_beside_refused_where_its_evals_cannot_step_beside():
    """One rule (validate.beside_obstacle) for the refusal and for the preset's fallback note."""
    names = envs.names()
    validate(tiny(eval_beside=True), names)
    for kw, why in (
        ({"eval_episodes": 0}, "the run has no evals"),
        ({"eval_every": 0}, "the run has no evals"),
        ({"eval_deterministic": False}, "its evals sample their actions"),
    ):
        with pytest.raises(ConfigError, match=rf"^--eval-beside: got True, but {why}"):
            validate(tiny(eval_beside=True, **kw), names)


def test_help_lists_presets_and_documents_the_flags(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--preset" in out
    for name in PRESETS:
        if not name.startswith("dmc/"):  # the 25 DM Control tasks: one line for all
            assert f"{name}: num_envs=" in out, name
    assert "dmc/*: the locomotion scale" in out
    assert "--flow-steps" in out and "Euler steps K of the flow policy" in out
    assert "--restore" in out and "--eval-only" in out


# ------------------------------------------------------------------------------------- --restore


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A run dir as train() leaves one: config.json and a checkpoint (of the initial state)."""
    d = tmp_path_factory.mktemp("saved") / "run"
    cfg = tiny(run_dir=str(d))
    state = Run(cfg, envs.make(cfg.env, episode_length=cfg.episode_length)).init(
        jax.random.PRNGKey(0)
    )
    d.mkdir()
    (d / "config.json").write_text(json.dumps({**cfg.to_dict(), "version": __version__}))
    with Checkpointer(d) as ckpt:
        ckpt.save(0, state, config=cfg.to_dict())
    return cfg, d


@pytest.fixture
def run_copy(saved_run, tmp_path) -> Path:
    return Path(shutil.copytree(saved_run[1], tmp_path / "run"))


def test_restore_of_a_dir_without_checkpoints(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert cli.main(["--restore", str(tmp_path / "empty")]) == 2
    line = error_line(capsys)
    assert line.startswith("error: --restore: no checkpoint in"), line
    (tmp_path / "empty" / "checkpoints").mkdir()
    assert cli.main(["--restore", str(tmp_path / "empty")]) == 2
    assert error_line(capsys).startswith("error: --restore: no checkpoint in")
    assert [p.name for p in (tmp_path / "empty").iterdir()] == ["checkpoints"]


RESTORE_ERRORS = {
    "shape-flag": (["--num-envs", "8"], "--num-envs", "cannot change on --restore"),
    "network-flag": (["--d-model", "32"], "--d-model", "cannot change on --restore"),
    "physics-flag": (["--physics", "warp"], "--physics", "cannot change on --restore"),
    "video-without-eval-only": (["--video", "out.mp4"], "--video", "--eval-only"),
    "video-not-mp4": (["--eval-only", "--video", "out.avi"], "--video", ".mp4"),
}


@pytest.mark.parametrize("argv,name,text", RESTORE_ERRORS.values(), ids=RESTORE_ERRORS.keys())
def test_bad_flag_on_restore_is_refused_and_nothing_is_written(
    argv, name, text, run_copy, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    before = snapshot(run_copy)
    assert cli.main(["--restore", str(run_copy), *argv]) == 2
    line = error_line(capsys)
    assert line.startswith(f"error: {name}:") and text in line, line
    assert snapshot(run_copy) == before
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_a_resume_that_cannot_train_on_is_refused(run_copy, saved_run, capsys):
    """From an older checkpoint than the newest (its successors would be overwritten), or of a
    run that already has all its steps: one line, nothing written."""
    cfg, _ = saved_run
    state = Run(cfg, envs.make(cfg.env, episode_length=cfg.episode_length)).init(
        jax.random.PRNGKey(0)
    )
    with Checkpointer(run_copy) as ckpt:
        ckpt.save(cfg.total_steps, state, config=cfg.to_dict())
    before = snapshot(run_copy)
    assert cli.main(["--restore", str(run_copy), "--checkpoint-step", "0"]) == 2
    assert "--checkpoint-step: training continues from the newest checkpoint (512)" in (
        error_line(capsys)
    )
    assert cli.main(["--restore", str(run_copy)]) == 2
    line = error_line(capsys)
    assert line.startswith("error: --total-steps: the run already has 512 env steps"), line
    assert snapshot(run_copy) == before


def test_restore_may_change_total_steps(saved_run):
    saved, d = saved_run
    cfg, control = cli.parse(["--restore", str(d), "--total-steps", "4096"])
    assert cfg.total_steps == 4096 and control.restore == str(d)
    assert dataclasses.replace(cfg, total_steps=saved.total_steps) == saved


def test_restore_refuses_a_checkpoint_of_another_config(run_copy, capsys):
    """config.json says 8 envs, the checkpoint holds 4: the shape check names the difference."""
    saved = json.loads((run_copy / "config.json").read_text())
    (run_copy / "config.json").write_text(json.dumps({**saved, "num_envs": 8}))
    assert cli.main(["--restore", str(run_copy)]) == 2
    line = error_line(capsys)
    assert "checkpoint at step 0 does not match this config" in line, line
    assert "has shape (4, 512" in line and "needs (8, 256" in line, line


def test_restore_of_a_corrupted_checkpoint(run_copy, capsys):
    """A torn tree metadata file; the check runs before any array is read."""
    meta = run_copy / "checkpoints" / "0" / "state" / "_METADATA"
    meta.write_text(meta.read_text()[:100])
    for argv in (["--restore", str(run_copy)], ["--restore", str(run_copy), "--eval-only"]):
        assert cli.main(argv) == 2
        line = error_line(capsys)
        assert "checkpoint at step 0" in line and "is unreadable (corrupted?)" in line, line


def test_config_round_trips_through_json():
    cfg = tiny(critic_hidden=(16, 8), target_entropy=-1.5)
    assert Config.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match="unknown fields"):
        Config.from_dict({**cfg.to_dict(), "no_such_flag": 1})
    # Configs saved before --physics existed ran MJX's JAX code.
    old = {k: v for k, v in cfg.to_dict().items() if k != "physics"}
    assert Config.from_dict(old).physics == "jax"


def test_deterministic_sets_the_xla_flag_once(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_foo=1")
    cli._deterministic_xla()
    cli._deterministic_xla()
    import os

    assert os.environ["XLA_FLAGS"] == "--xla_foo=1 --xla_gpu_deterministic_ops=true"


@pytest.mark.parametrize("physics, noted", [("auto", True), ("jax", False)])
def test_a_crash_under_auto_chosen_warp_says_how_to_avoid_it(physics, noted, monkeypatch):
    import envs as envs_mod
    from fpdrl_mjx import setup as setup_mod

    def resolve_physics(name, physics, platform):  # as on a GPU with warp-lang: auto is warp
        return "warp" if physics == "auto" else physics

    def make_env(cfg):  # Warp's kernels fail as the env is built
        raise RuntimeError("kernel launch failed")

    monkeypatch.setattr(envs_mod, "resolve_physics", resolve_physics)
    monkeypatch.setattr(setup_mod, "make_env", make_env)
    with pytest.raises(RuntimeError) as e:
        cli.main(["--env", "ant", "--preset", "smoke", "--physics", physics])
    notes = getattr(e.value, "__notes__", [])
    assert any("--physics jax" in n for n in notes) == noted


def test_ant_preset_takes_hutchinson2_and_a_flag_restores_the_papers_trace():
    # the preset is a default like any other: a flag given on the command line wins
    assert cli.parse(["--env", "ant"])[0].trace == "hutchinson2"
    assert cli.parse(["--env", "ant", "--trace", "auto"])[0].trace == "auto"
    # humanoid takes ant's flow and critic settings (presets.FLOW_AT_SCALE, CRITIC_AT_SCALE), over
    # its own scale
    humanoid = cli.parse(["--env", "humanoid"])[0]
    assert (humanoid.trace, humanoid.actor_log_prob) == ("hutchinson2", "exact")
    assert (humanoid.flow_steps, humanoid.actor_batch_size) == (2, 512)
    assert (humanoid.num_layers, humanoid.critic_layer_norm) == (1, True)
    assert (humanoid.reward_scale, humanoid.total_steps) == (0.1, 30_670_848)
    # ant and humanoid run for the ~9 minutes their results are measured at, in whole chunks
    ant_steps = cli.parse(["--env", "ant"])[0].total_steps
    assert ant_steps == 45_088_768 and ant_steps % 262_144 == humanoid.total_steps % 262_144 == 0
    # with an eval every 1M env steps, as those results are measured: two slots beside training
    assert cli.parse(["--env", "ant"])[0].eval_slots() == humanoid.eval_slots() == 2
    assert cli.parse(["--env", "halfcheetah"])[0].trace == "auto"  # not measured there: the paper's
    # --preset paper: the env's scale, the paper's (and standard SAC's) values
    paper, ant = cli.parse(["--env", "ant", "--preset", "paper"])[0], cli.parse(["--env", "ant"])[0]
    assert (paper.trace, paper.gamma, paper.tau) == ("auto", 0.99, 0.005)
    assert paper.critic_hidden == (256, 256, 256) and not paper.critic_layer_norm
    assert (paper.num_envs, paper.batch_size, paper.total_steps) == (
        ant.num_envs,
        ant.batch_size,
        ant.total_steps,
    )
    assert cli.parse(["--env", "humanoid", "--preset", "paper"])[0].reward_scale == 1.0
    assert (ant.actor_batch_size, paper.actor_batch_size) == (512, None)
    assert (ant.flow_steps, ant.actor_log_prob) == (2, "exact")
    assert (paper.flow_steps, paper.actor_log_prob) == (4, "trace")
    # one Transformer block and LayerNorm critics at ant's scale; two blocks, plain critics in paper
    assert (ant.num_layers, ant.critic_layer_norm) == (1, True)
    assert paper.num_layers == 2
    assert cli.parse(["--env", "ant", "--num-layers", "2"])[0].num_layers == 2
    assert not cli.parse(["--env", "ant", "--no-critic-layer-norm"])[0].critic_layer_norm
    # ant's critics at 1e-3; humanoid's and the paper's at SAC's 3e-4; a flag wins
    assert (ant.critic_lr, humanoid.critic_lr, paper.critic_lr) == (1e-3, 3e-4, 3e-4)
    assert (ant.actor_lr, ant.alpha_lr) == (3e-4, 3e-4)
    assert cli.parse(["--env", "ant", "--critic-lr", "3e-4"])[0].critic_lr == 3e-4


def test_locomotion_evals_average_128_episodes_as_brax_does():
    # as Brax's PPO and SAC evaluate (num_eval_envs=128), so best-eval figures set beside theirs
    # carry the same noise; --preset paper at the env's scale keeps it, the v4 protocol takes 10
    for env in ("ant", "humanoid", "halfcheetah", "Ant-v4"):
        assert cli.parse(["--env", env])[0].eval_episodes == 128, env
    assert cli.parse(["--env", "ant", "--preset", "paper"])[0].eval_episodes == 128
    assert cli.parse(["--env", "Hopper-v4", "--preset", "paper"])[0].eval_episodes == 10
    assert cli.parse(["--env", "ant", "--eval-episodes", "10"])[0].eval_episodes == 10
    assert cli.parse(["--env", "inverted_pendulum", "--preset", "smoke"])[0].eval_episodes == 4


def test_locomotion_evals_step_beside_training_where_the_run_can_take_them():
    # the presets' --eval-beside on one device with deterministic evals (this CPU has one);
    # where the run's evals cannot step beside training, in their own program; given, as given
    beside = lambda *argv: cli.parse(list(argv))[0].eval_beside  # noqa: E731
    for env in ("ant", "humanoid", "halfcheetah", "Ant-v4", "dmc/CheetahRun"):
        assert beside("--env", env), env
    assert beside("--env", "ant", "--preset", "paper") and beside("--env", "ant", "--seed", "3")
    assert not beside("--env", "ant", "--num-devices", "2")
    assert not beside("--env", "ant", "--no-eval-deterministic")
    assert not beside("--env", "ant", "--eval-episodes", "0")
    assert not beside("--env", "ant", "--no-eval-beside")
    assert beside("--env", "ant", "--eval-beside", "--num-devices", "2")  # validate refuses it
    assert not beside("--env", "Hopper-v4", "--preset", "paper")
    assert not beside("--env", "inverted_pendulum") and not beside("--env", "point")


def test_ant_presets_exact_density_is_dropped_where_the_run_has_no_flow_log_prob():
    # the SAC mode and the other algorithms run on ant's preset; the flag itself stays refused
    sac = cli.parse(["--env", "ant", "--actor", "gaussian", "--critic", "mean"])[0]
    assert (sac.actor_log_prob, sac.actor_batch_size) == ("trace", 512)
    for algo in ("td3", "dacer", "sac-flow", "dsac-t"):
        assert cli.parse(["--env", "ant", "--algo", algo])[0].actor_log_prob == "trace"
    flow_sac = cli.parse(["--env", "ant", "--algo", "sac", "--actor", "flow"])[0]
    assert flow_sac.actor_log_prob == "exact"
    for given in (["--actor-log-prob", "exact"], ["--actor_log_prob=exact"]):
        flagged = ["--env", "ant", "--actor", "gaussian", *given]
        assert cli.parse(flagged)[0].actor_log_prob == "exact"  # kept: validate refuses it


def test_ant_presets_actor_rows_must_divide_a_batch_given_on_the_command_line():
    assert cli.parse(["--env", "ant", "--batch-size", "4096"])[0].actor_batch_size == 512
    with pytest.raises(ConfigError, match="ant preset trains the actor on 512 rows"):
        cli.parse(["--env", "ant", "--batch-size", "768"])
    both = ["--env", "ant", "--batch-size", "768", "--actor-batch-size", "256"]
    assert cli.parse(both)[0].actor_batch_size == 256


def test_a_task_keeps_its_episode_length_under_another_preset():
    # Reacher-v4's 50 steps are gymnasium's TimeLimit: part of the task, not of a preset
    for preset in (None, "smoke", "paper"):
        argv = ["--env", "Reacher-v4"] + (["--preset", preset] if preset else [])
        assert cli.parse(argv)[0].episode_length == 50, preset
    assert cli.parse(["--env", "Reacher-v4", "--episode-length", "80"])[0].episode_length == 80
    assert cli.parse(["--env", "inverted_pendulum", "--preset", "smoke"])[0].episode_length == 1000


def test_paper_preset_on_a_v4_task_is_the_papers_protocol():
    # 1M env steps of one env, one update of batch 256 per env step, 11 evals of 10 episodes in
    # the last 10% (the report's window); the paper's algorithm values; flags still win
    cfg = cli.parse(["--env", "Hopper-v4", "--preset", "paper"])[0]
    assert (cfg.num_envs, cfg.updates_per_step, cfg.batch_size) == (1, 1, 256)
    assert (cfg.total_steps, cfg.buffer_size, cfg.learning_starts) == (10**6, 10**6, 10_000)
    evals = range(cfg.eval_every, cfg.total_steps + 1, cfg.eval_every)
    assert sum(s >= 0.9 * cfg.total_steps for s in evals) == 11 and cfg.eval_episodes == 10
    assert cfg.total_steps % cfg.steps_per_chunk() == 0  # no short last chunk
    assert (cfg.gamma, cfg.tau, cfg.trace) == (0.99, 0.005, "auto")
    # a baseline keeps its own settings under the protocol (td3: its policy delay)
    td3 = cli.parse(["--env", "Hopper-v4", "--preset", "paper", "--algo", "td3"])[0]
    assert (td3.policy_delay, td3.num_envs, td3.batch_size) == (2, 1, 256)
    wide = cli.parse(["--env", "Hopper-v4", "--preset", "paper", "--num-envs", "16",
                      "--updates-per-step", "16"])[0]  # fmt: skip
    assert (wide.num_envs, wide.updates_per_step, wide.total_steps) == (16, 16, 10**6)


# ------------------------------------------------------------------------ compilation cache


def test_compile_cache_auto_off_and_a_named_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("FPDRL_MJX_CACHE", str(tmp_path / "root"))
    jax.config.update("jax_compilation_cache_dir", None)  # as a process without the env var
    jax.config.update("jax_compilation_cache_max_size", -1)  # JAX's default (conftest restores)
    assert cli.compile_cache("auto") == str(tmp_path / "root" / "xla")
    assert jax.config.jax_compilation_cache_max_size == cli.DEFAULT_CACHE_BYTES  # bounded
    assert (tmp_path / "root" / "xla").is_dir()
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "root" / "xla")
    assert cli.compile_cache("off") is None and jax.config.jax_compilation_cache_dir is None
    assert cli.compile_cache(str(tmp_path / "mine")) == str(tmp_path / "mine")
    # auto keeps a folder already chosen ($JAX_COMPILATION_CACHE_DIR is read by JAX itself)
    assert cli.compile_cache("auto") == str(tmp_path / "mine")


def test_compile_cache_default_never_stops_a_run_a_named_one_must_work(
    tmp_path, monkeypatch, capsys
):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("FPDRL_MJX_CACHE", str(tmp_path / "file" / "root"))  # under a file
    jax.config.update("jax_compilation_cache_dir", None)
    assert cli.compile_cache("auto") is None  # off, quietly
    monkeypatch.chdir(tmp_path)
    assert cli.main(["--env", "point", "--compile-cache", "file/xla"]) == 2
    line = error_line(capsys)
    assert line.startswith("error: --compile-cache: cannot use file/xla"), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # no run dir was made


def test_default_run_dir_is_one_folder_for_a_dmc_task() -> None:
    import dataclasses

    from fpdrl_mjx.rundir import default_run_dir

    cfg = dataclasses.replace(Config(), env="dmc/CheetahRun")
    path = default_run_dir(cfg)
    assert path.parent.name == "runs" and path.name.startswith("dmc-CheetahRun-flow-quantile-0-")
