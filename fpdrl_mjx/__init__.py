"""fpdrl-mjx: FP-DRL (flow policy + quantile critic, SAC-style) on MuJoCo MJX, one compiled loop."""

__version__ = "0.1.0"
