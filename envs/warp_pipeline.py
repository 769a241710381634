"""Brax tasks on MJX's Warp implementation (MuJoCo Warp kernels called from JAX).

Brax's MJX pipeline calls `mjx.step` on a model made for MJX's JAX implementation. This module
gives a Brax task a pipeline (`init`, `step`) on a Warp model instead; the task's own code
(observations, rewards, termination, reset noise) is unchanged, and it reads the same fields
(q, qd, link transforms x and velocities xd, computed as Brax's pipeline computes them).

Batching. MuJoCo Warp steps all worlds in one kernel launch per stage. Under `jax.vmap`, MJX
turns the vmapped call into one call over all worlds, so the per-env Brax code stays as it is.
Most of Warp's data is per world, but its contact buffer is one array shared by all worlds
(`naconmax` entries, filled by every world's collision pass) with a few counters. Such fields
are scratch, rewritten from zero at every step, so they are not carried in the env state:
each call builds them afresh (inside vmap they are unbatched: one buffer for all worlds) and
drops them from its result. The state then holds per-world arrays only, which the auto-reset,
the device sharding and the checkpoints treat like any other batched leaf.

`worlds` is the most worlds one call steps (envs per device times seeds); the contact buffer
is MuJoCo Warp's own per-world default times that. Warp prints an overflow warning if a
step ever needs more.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def warp_installed() -> bool:
    """Whether MJX's Warp implementation can be used (the `warp-lang` package is importable)."""
    try:
        from mujoco.mjx.warp import WARP_INSTALLED
    except ImportError:  # an mjx without Warp support
        return False
    return bool(WARP_INSTALLED)


def warp_has_cuda() -> bool:
    """Whether warp-lang is installed and finds a CUDA device (its driver loads)."""
    if not warp_installed():
        return False
    import warp

    return bool(warp.is_cuda_available())


# Solver options Brax sets on its MJX System (sys.opt) without writing them into sys.mj_model
# (ant and humanoid: iterations 1, ls_iterations 4, Euler damping off).
_SOLVER_OPTIONS = ("timestep", "iterations", "ls_iterations", "solver", "cone", "tolerance",
                   "ls_tolerance", "impratio", "integrator", "jacobian", "disableflags",
                   "enableflags")  # fmt: skip


def task_model(sys: Any, keep: tuple[str, ...] = ()) -> Any:
    """The MuJoCo model a Brax MJX task simulates: a copy of `sys.mj_model` with the solver
    options of `sys.opt` (what MJX's JAX code runs with), except the options named in `keep`,
    which stay as the task's XML sets them."""
    import copy

    mj_model = copy.deepcopy(sys.mj_model)
    for name in _SOLVER_OPTIONS:
        value = getattr(sys.opt, name, None)
        if name in keep or value is None:
            continue
        current = getattr(mj_model.opt, name)
        if not np.isclose(float(value), float(current), rtol=1e-6, atol=0.0):  # float32 sys.opt
            setattr(mj_model.opt, name, type(current)(value))
    return mj_model


# Warp keeps the XML's solver iteration counts (ant 4 / 50 line-search, humanoid 8 / 50): at
# Brax's 1 iteration / 4 line-search steps its Newton solve departs from MuJoCo's C code (one
# humanoid env step: 1.3 off in joint velocities, MJX's JAX code 4e-5), while with the XML's
# counts it agrees with C to ~1e-5; it stops early where the solve has converged.
WARP_KEEPS = ("iterations", "ls_iterations")


def shared_fields(template: Any) -> dict[str, Any]:
    """MJX-Warp's shared (not per-world) Data fields of `template` (an mjx.Data made with
    impl='warp'): name -> (shape, fill value, dtype) where the array is one value throughout
    (the contact buffer: zeros, -1 addresses), else the array itself. Built inside a traced
    step from this, a buffer of naconmax contacts is no baked constant."""
    from mujoco.mjx.warp import types as warp_types

    fields: dict[str, Any] = {}
    for name, batched in warp_types._BATCH_DIM["Data"].items():
        value = getattr(template._impl, name, None)
        if batched or not isinstance(value, jax.Array):
            continue
        host = np.asarray(value)
        uniform = host.size == 0 or bool((host == host.flat[0]).all())
        fill = host.flat[0] if host.size else 0
        fields[name] = (host.shape, fill, host.dtype) if uniform else value
    return fields


def _quaternion_slices(mj_model: Any) -> list[tuple[int, int]]:
    """qpos slices holding unit quaternions (free joints' orientation, ball joints)."""
    import mujoco

    out = []
    for j in range(mj_model.njnt):
        adr, kind = int(mj_model.jnt_qposadr[j]), int(mj_model.jnt_type[j])
        if kind == mujoco.mjtJoint.mjJNT_FREE:
            out.append((adr + 3, adr + 7))
        elif kind == mujoco.mjtJoint.mjJNT_BALL:
            out.append((adr, adr + 4))
    return out


class WarpPipeline:
    """Brax-pipeline `init` / `step` for one Brax MJX task, on a Warp model of its MuJoCo model.

    `env` is the Brax env (its `sys` keeps serving the task code: link inertias, actuator
    gears, body indices); `worlds` the most envs (x seeds) that one call steps.
    """

    def __init__(self, env: Any, worlds: int) -> None:
        import warnings

        from mujoco import mjx
        from mujoco.mjx.third_party.mujoco_warp._src import io as mjwp_io
        from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

        if worlds < 1:
            raise ValueError(f"worlds must be >= 1, got {worlds}")
        self.sys = env.sys
        self.n_frames = int(env._n_frames)
        self.mj_model = mj_model = task_model(self.sys, keep=WARP_KEEPS)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = mjx.put_model(mj_model, impl="warp")
        # The solver reaching its iteration cap is normal for these tasks (MJX's JAX solver
        # stops there silently); keep Warp's other overflow warnings (contacts, constraints).
        opt_impl = model.opt._impl
        quiet = int(opt_impl.warn_overflow) & ~int(OverflowType.ITERATIONS)
        opt = model.opt.replace(_impl=opt_impl.replace(warn_overflow=quiet))
        self.model = model.replace(opt=opt)
        self.nconmax = int(mjwp_io._default_nconmax(mj_model))
        self.worlds = int(worlds)
        self.template = mjx.make_data(mj_model, impl="warp", naconmax=self.nconmax * self.worlds)
        self.scratch = shared_fields(self.template)  # rebuilt inside each traced step
        self.template = self._without_scratch(self.template)  # per-world fields of one world
        self._quats = _quaternion_slices(mj_model)

    def _with_scratch(self, data: Any) -> Any:
        fields = {
            name: jnp.full(*spec) if isinstance(spec, tuple) else spec
            for name, spec in self.scratch.items()
        }
        return data.replace(_impl=data._impl.replace(**fields))

    def _without_scratch(self, data: Any) -> Any:
        return data.replace(_impl=data._impl.replace(**{name: None for name in self.scratch}))

    def _brax_state(self, data: Any) -> Any:
        """Brax's pipeline state of an mjx.Data: q, qd, link transforms and velocities, as in
        brax.mjx.pipeline (contacts are not converted: no task reads them)."""
        from brax import base
        from brax.mjx.base import State

        x = base.Transform(pos=data.xpos[1:], rot=data.xquat[1:])
        cvel = base.Motion(vel=data.cvel[1:, 3:], ang=data.cvel[1:, :3])
        offset = data.xpos[1:, :] - data.subtree_com[self.sys.body_rootid[1:]]
        xd = base.Transform.create(pos=offset).vmap().do(cvel)
        data = self._without_scratch(data)
        return State(q=data.qpos, qd=data.qvel, x=x, xd=xd, contact=None, **data.__dict__)

    @staticmethod
    def _mjx_data(state: Any) -> Any:
        from mujoco import mjx

        names = [f.name for f in mjx.Data.fields()]
        return mjx.Data(**{name: getattr(state, name) for name in names})

    def init(
        self,
        q: jax.Array,
        qd: jax.Array,
        act: jax.Array | None = None,
        ctrl: jax.Array | None = None,
    ) -> Any:
        """Brax's `pipeline_init`: the state at joint positions q and velocities qd."""
        from mujoco import mjx

        # MJX's JAX kinematics writes normalised quaternions back into qpos; Warp's does not.
        for lo, hi in self._quats:
            quat = q[lo:hi]
            q = q.at[lo:hi].set(quat / jnp.linalg.norm(quat))
        data = self._with_scratch(self.template).replace(qpos=q, qvel=qd)
        if act is not None:
            data = data.replace(act=act)
        if ctrl is not None:
            data = data.replace(ctrl=ctrl)
        return self._brax_state(mjx.forward(self.model, data))

    def step(self, state: Any, action: jax.Array) -> Any:
        """Brax's `pipeline_step`: n_frames physics substeps with the control held."""
        from mujoco import mjx

        data = self._with_scratch(self._mjx_data(state)).replace(ctrl=action)
        substep = lambda d, _: (mjx.step(self.model, d), None)  # noqa: E731
        data = jax.lax.scan(substep, data, None, self.n_frames)[0]
        return self._brax_state(data)
