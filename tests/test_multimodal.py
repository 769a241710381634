"""The multimodal demo: a flow policy keeps both optima of the two-bump bandit, a Gaussian cannot.

One `run_demo` (both trainings, ~1-1.5 minutes on 2 CPU cores) is shared by the tests.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fpdrl_mjx.demos import multimodal

SAMPLES = 4096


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


@pytest.mark.slow
def test_gaussian_policy_cannot_keep_both_modes(demo: dict[str, Any]) -> None:
    # A unimodal policy either commits to one optimum or straddles them with its mass in the
    # zero-reward valley. A tanh-Gaussian cannot put 30% within 0.15 of both: even centred
    # at 0 with the best width it reaches ~16% at each (mass of N(0, 0.7) on atanh([0.45, 0.75])).
    gauss, flow = demo["gaussian"], demo["flow"]
    assert np.all(np.abs(gauss["samples"]) < 1.0)
    g_cover = min(gauss["frac_minus"], gauss["frac_plus"])
    assert g_cover < 0.3
    assert g_cover < min(flow["frac_minus"], flow["frac_plus"])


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
