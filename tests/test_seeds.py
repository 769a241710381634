"""--num-seeds S: one vmapped program equals S single-seed runs of those seeds."""

import dataclasses
import json

import jax
import numpy as np
import pytest
from test_loop import tiny

from fpdrl_mjx import cli, train

pytestmark = pytest.mark.usefixtures("jax_cache")

SEEDS = (5, 6, 7)


def run(tmp_path, name, **kw):
    cfg = dataclasses.replace(
        tiny(total_steps=384, eval_every=192, checkpoint_every=0),
        run_dir=str(tmp_path / name),
        **kw,
    )
    return train.train(cfg, quiet=True)


def test_three_seeds_in_one_program_equal_three_single_runs(tmp_path, capsys):
    multi = run(tmp_path, "multi", seed=SEEDS[0], num_seeds=len(SEEDS))
    singles = [run(tmp_path, f"s{s}", seed=s) for s in SEEDS]
    for i, single in enumerate(singles):
        mine = jax.tree.map(lambda x, i=i: np.asarray(x)[i], multi.state.learner)
        for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(single.state.learner), strict=True):
            # vmapped matmuls sum in another order: float drift over ~100 updates, no more
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=5e-4)
        recs = [r for r in multi.records if r["seed"] == SEEDS[i]]
        assert [r["env_steps"] for r in recs] == [r["env_steps"] for r in single.records]
        for r, q in zip(recs, single.records, strict=True):
            for k in ("critic_loss", "alpha", "train_return", "eval_return"):
                if k in q:
                    np.testing.assert_allclose(r[k], q[k], rtol=1e-3, atol=1e-3)
    # The seeds really differ, and the metrics file keeps them apart.
    a0 = np.asarray(jax.tree.leaves(multi.state.learner.actor)[0])
    assert not np.allclose(a0[0], a0[1])
    lines = [json.loads(x) for x in (tmp_path / "multi" / "metrics.jsonl").read_text().splitlines()]
    assert sorted({r["seed"] for r in lines}) == list(SEEDS)

    # --eval-only on the multi-seed checkpoint reports each seed's logged eval.
    assert cli.main(["--restore", str(tmp_path / "multi"), "--eval-only", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    logged = {r["seed"]: r["eval_return"] for r in multi.records if "eval_return" in r}
    for s in out["seeds"]:
        np.testing.assert_allclose(s["eval_return"], logged[s["seed"]], rtol=1e-6)
