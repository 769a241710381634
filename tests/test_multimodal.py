"""The multimodal demo: a flow policy keeps both optima of the two-bump bandit, a Gaussian cannot.

One `run_demo` (both trainings, ~1-1.5 minutes on 2 CPU cores) is shared by the tests.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fpdrl_mjx.demos import multimodal

SAMPLES = 4096
pytestmark = pytest.mark.optimized  # the demo's two trainings: their time is in running


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("modes") / "modes.png"
    res = multimodal.run_demo(seed=0, samples=SAMPLES, out=out)
    res["out"] = out
    for actor in multimodal.ACTORS:
        r = res[actor]
        print(
            f"\n{actor}: {r['frac_minus']:.3f} near -0.6, {r['frac_plus']:.3f} near +0.6, "
            f"mean reward {r['mean_reward']:.3f}, mode action {r['mode_action']:+.3f}, "
            f"alpha {r['alpha']:.4f}, {r['seconds']:.0f} s"
        )
    print(f"demo total {res['seconds']:.0f} s")
    return res


@pytest.mark.slow
def test_flow_policy_covers_both_optima(demo: dict[str, Any]) -> None:
    flow = demo["flow"]
    assert flow["samples"].shape == (SAMPLES,)
    assert flow["frac_minus"] >= 0.3, flow["frac_minus"]
    assert flow["frac_plus"] >= 0.3, flow["frac_plus"]


def tanh_gaussian_max_cover() -> float:
    """The most a tanh-Gaussian can put within RADIUS of both optima at once: max over (mu,
    sigma) of the smaller of its two masses there (at mu = 0, sigma ~0.71: ~0.162)."""
    phi = np.vectorize(lambda x: 0.5 * (1.0 + math.erf(x / math.sqrt(2.0))))
    lo, hi = (
        np.arctanh(multimodal.CENTRE - multimodal.RADIUS),
        np.arctanh(multimodal.CENTRE + multimodal.RADIUS),
    )
    mu, sigma = np.meshgrid(np.linspace(-2, 2, 81), np.linspace(0.05, 3, 296))
    plus = phi((hi - mu) / sigma) - phi((lo - mu) / sigma)
    minus = phi((-lo - mu) / sigma) - phi((-hi - mu) / sigma)
    return float(np.max(np.minimum(plus, minus)))


def test_tanh_gaussian_max_cover():
    assert 0.15 < tanh_gaussian_max_cover() < 0.17


@pytest.mark.slow
def test_gaussian_policy_cannot_keep_both_modes(demo: dict[str, Any]) -> None:
    # The Gaussian run's samples are a tanh-Gaussian's (within the sampling error of 4096
    # draws of that bound), so it covers both optima far less than the flow does.
    gauss, flow = demo["gaussian"], demo["flow"]
    assert np.all(np.abs(gauss["samples"]) < 1.0)
    g_cover = min(gauss["frac_minus"], gauss["frac_plus"])
    assert g_cover <= tanh_gaussian_max_cover() + 0.02, g_cover
    assert g_cover < min(flow["frac_minus"], flow["frac_plus"]) - 0.1


@pytest.mark.slow
def test_demo_writes_the_plot(demo: dict[str, Any]) -> None:
    out: Path = demo["out"]
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_mode_fractions() -> None:
    a = np.array([-0.6, -0.5, -0.44, 0.0, 0.6, 0.74, 0.76, 1.0])
    assert multimodal.mode_fractions(a) == {"frac_minus": 0.25, "frac_plus": 0.25}


def test_demo_config_differs_only_in_the_actor() -> None:
    flow, gauss = (multimodal.demo_config(a, seed=3) for a in multimodal.ACTORS)
    assert flow.actor == "flow" and gauss.actor == "gaussian"
    assert flow.critic == gauss.critic == "quantile"
    assert flow.gamma == 0.0 and flow.env == "multimodal" and flow.seed == 3
    d_flow, d_gauss = flow.to_dict(), gauss.to_dict()
    assert {k for k in d_flow if d_flow[k] != d_gauss[k]} == {"actor"}
