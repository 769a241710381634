"""Shared test settings: CPU only, float32, quiet Brax warnings."""

import os
import warnings

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
warnings.filterwarnings("ignore", message=".*Brax System, piplines and environments.*")
