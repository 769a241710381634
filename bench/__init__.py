"""Benchmarks and probes of fpdrl-mjx; their results, with card, command and date, are in
BENCHMARKS.md.

Every script runs from the repository root as a module, `python -m bench.NAME --help` (the
GPU ones on the device machine, after `source bench/device/gpu_prelude.sh`). Each writes a JSON
(`--out` or `--out-dir`) and prints a table last.

Harnesses, rerun whenever the code changes:

- `throughput`: whole-loop env-steps/s and updates/s, raw MJX stepping vs FP-DRL vs our SAC
  mode vs Brax SAC at equal batch, updates per step and widths (each variant in its own process).
- `learning`: eval return against wall-clock for a time budget, ours vs Brax PPO vs Brax SAC.
- `parity`: one `run.py` flag, two or more values, the same seeds: does it change what is learned?
- `seeds`: `--num-seeds N` in one program vs N sequential runs; the cost of `--deterministic`.
- `ablations`: the paper's ablations (actor x critic, quantiles N, flow steps K), its table.
- `memory`: a run's device memory by part and per env, and XLA's account of `train_chunk`.
- `profile_loop`: where the whole loop's time goes, named scope by named scope (a profile).
- `profile_step`: where one MJX env step's time goes, stage by stage and kernel by kernel.
- `env_step`: raw MJX stepping, variant by variant (Brax's pipeline, ours, XLA flags, Warp).
- `eval_beside`: an eval's cost in its own program against its envs stepped beside training's.
- `logprob`: the flow actor's log-prob cost, trace mode x action dim x matmul dtype.

Probes, `bench/probes/` (`python -m bench.probes.NAME`): one-off investigations whose result
is a paragraph of BENCHMARKS.md, kept so that paragraph can be rerun:

- `probes.actor_probe`: each actor fitting the SAC objective for a known critic (no env).
- `probes.physics_vs_c`: one env step on MJX's JAX code and on MuJoCo Warp against MuJoCo's C.
- `probes.sac_match`: our SAC mode against Brax's SAC at the very same settings.

Helpers (not scripts): `_trainer` runs `run.py` processes and reads their metrics back;
`_timing` times a jitted function (its first call, the median of later ones);
`_brax_compat` patches JAX for Brax 0.14.2 (import it before a Brax trainer runs).

Device plumbing, `bench/device/` (shell, run from the repository root): `fetch_wheels.sh` and
`fetch_warp.sh` pack, on this machine, what a device call carries; `gpu_prelude.sh` and
`warp_unpack.sh` are sourced on the device machine; `owed_gpu_runs.sh N` runs block N of the
GPU runs still owed (BENCHMARKS.md's table).

`bench` is not installed with the package: it is found because `python -m` puts the working
directory, the repository root, on the path, and its scripts start their child processes there.
"""

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
"""The repository root: where `run.py` is, and the working directory of the child processes
that the scripts start with `python -m bench.NAME`."""
