"""One gradient update against numpy: target critics, the lower-mean twin, reward scale, gamma,
the termination and validity masks, alpha log pi, the quantile Huber gradient, Adam, the
actor's reparameterised gradient, the temperature and the EMA, written out by hand.

The networks are linear (a linear twin quantile critic and a linear tanh-Gaussian actor), so
every gradient has a closed form; the update code is the trainer's own (`update.py`)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from fpdrl_mjx import update as U
from fpdrl_mjx.algos import ALGOS
from fpdrl_mjx.networks import Actor, Critic
from fpdrl_mjx.networks.base import tanh_squash
from fpdrl_mjx.types import Transition

B, S, D, N = 6, 3, 2, 4  # batch, obs dims, action dims, quantiles
H = dict(actor_lr=1e-2, critic_lr=2e-2, alpha_lr=3e-2, gamma=0.9, tau=0.1, reward_scale=2.0,
         kappa=0.5, init_alpha=0.3, policy_delay=1, target_entropy=-1.5, exploration_noise=0.1,
         target_noise=0.2, target_noise_clip=0.5)  # fmt: skip
LOG_2PI = math.log(2 * math.pi)


def linear_critic() -> Critic:
    """Q_k(s, a) = [s, a] W_k + b_k: [2, B, N]."""

    def init(key, obs, act):
        kw, kb = jax.random.split(key)
        return {"w": jax.random.normal(kw, (2, S + D, N)), "b": jax.random.normal(kb, (2, N))}

    def apply(p, obs, act):
        x = jnp.concatenate([obs, act], -1)
        return jnp.einsum("bi,kin->kbn", x, p["w"]) + p["b"][:, None, :]

    return Critic(init=init, apply=apply)


def linear_actor() -> Actor:
    """a = tanh(s M + exp(log_std) eps), eps from each row's key."""

    def init(key, obs):
        return {"m": 0.5 * jax.random.normal(key, (S, D)), "log_std": jnp.array([-0.3, 0.2])}

    def sample(p, obs, keys):
        eps = jax.vmap(lambda k: jax.random.normal(k, (D,)))(keys)
        u = obs @ p["m"] + jnp.exp(p["log_std"]) * eps
        logp_u = jnp.sum(-0.5 * eps**2 - p["log_std"] - 0.5 * LOG_2PI, -1)
        return tanh_squash(u, logp_u)

    return Actor(init=init, sample=sample, mode=None, sample_exact=sample, exact_log_prob=True)


def adam_first_step(g, lr):
    """Adam's first update from zero moments (bias-corrected): -lr g / (|g| + eps)."""
    return -lr * g / (np.abs(g) + 1e-8)


@pytest.mark.parametrize("stride", [1, 2])
def test_one_update_against_numpy(stride):
    """stride 2: --actor-batch-size of half the batch, the actor and alpha on rows 0, 2, 4."""
    rng = np.random.default_rng(0)
    obs, next_obs = rng.normal(size=(B, S)), rng.normal(size=(B, S))
    action = np.tanh(rng.normal(size=(B, D)))
    reward = rng.normal(size=B)
    terminated = np.array([0, 1, 0, 0, 1, 0], float)
    valid = np.array([1, 1, 1, 0, 1, 1], float)  # row 3: non-finite physics, masked out
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    batch = Transition(
        obs=f32(obs), action=f32(action), reward=f32(reward), next_obs=f32(next_obs),
        terminated=f32(terminated), valid=f32(valid),
    )  # fmt: skip

    lr = U.Learner(
        algo=ALGOS["fpdrl"], actor=linear_actor(), critic=linear_critic(), distributional=True,
        max_grad_norm=None,
        policy_delay=1, all_reduce=lambda x: x, batch_keys=lambda k: jax.random.split(k, B),
        actor_stride=stride,
    )  # fmt: skip
    h = U.make_hyper(H)
    ls0 = U.init_learner(lr, h, jax.random.PRNGKey(1), jax.random.PRNGKey(2), S, D)
    # targets apart from the online critics, as after some updates
    ls0 = ls0.replace(target_critic=jax.tree.map(lambda x: x + 0.3, ls0.critic))
    key = jax.random.PRNGKey(3)
    ls1, m = jax.jit(lambda ls: U.update(lr, h, ls, batch, batch.obs, batch.next_obs, key))(ls0)

    # ---- numpy: the same step by hand (float64)
    npf = lambda t: jax.tree.map(lambda x: np.asarray(x, np.float64), t)  # noqa: E731
    actor, critic, target = npf(ls0.actor), npf(ls0.critic), npf(ls0.target_critic)
    alpha = H["init_alpha"]
    k_next, k_pi = jax.random.split(key)
    eps_next = np.asarray(
        jax.vmap(lambda k: jax.random.normal(k, (D,)))(jax.random.split(k_next, B))
    )
    eps_pi = np.asarray(jax.vmap(lambda k: jax.random.normal(k, (D,)))(jax.random.split(k_pi, B)))

    def act(p, s, eps):
        std = np.exp(p["log_std"])
        u = s @ p["m"] + std * eps
        logp = np.sum(-0.5 * eps**2 - p["log_std"] - 0.5 * LOG_2PI, -1)
        logp -= np.sum(np.log(1 - np.tanh(u) ** 2), -1)
        return u, np.tanh(u), logp

    def q(p, s, a):  # [2, B, N]
        x = np.concatenate([s, a], -1)
        return np.einsum("bi,kin->kbn", x, p["w"]) + p["b"][:, None, :]

    count = valid.sum()
    # critic target: per row the target twin with the lower mean supplies all N quantiles
    _, a_next, logp_next = act(actor, next_obs, eps_next)
    zt = q(target, next_obs, a_next)
    pick = np.argmin(zt.mean(-1), axis=0)
    z = zt[pick, np.arange(B)]  # [B, N]
    y = H["reward_scale"] * reward[:, None] + H["gamma"] * (1 - terminated)[:, None] * (
        z - alpha * logp_next[:, None]
    )
    # quantile Huber loss of each twin and its gradient w.r.t. the twin's quantiles
    taus = (np.arange(N) + 0.5) / N
    x = np.concatenate([obs, action], -1)
    theta = q(critic, obs, action)  # [2, B, N]
    delta = y[None, :, None, :] - theta[..., None]  # [2, B, N (theta_i), N (y_j)]
    w = np.abs(taus[None, None, :, None] - (delta < 0))
    k = H["kappa"]
    hub = np.where(np.abs(delta) <= k, 0.5 * delta**2, k * (np.abs(delta) - 0.5 * k))
    per_row = (w * hub).sum((-1, -2)) / N  # [2, B]
    critic_loss = (per_row * valid).sum() / count
    dhub = np.where(np.abs(delta) <= k, delta, k * np.sign(delta))
    dtheta = -(w * dhub).sum(-1) / N * valid[None, :, None] / count  # [2, B, N]
    g_w = np.einsum("bi,kbn->kin", x, dtheta)
    g_b = dtheta.sum(1)
    critic1 = {
        "w": critic["w"] + adam_first_step(g_w, H["critic_lr"]),
        "b": critic["b"] + adam_first_step(g_b, H["critic_lr"]),
    }
    # actor: E[alpha log pi - min_k mean_i Q_k(s, a)] against the critic just updated, on the
    # actor's rows (every stride-th) with those rows' own noise
    obs, eps_pi, valid = obs[::stride], eps_pi[::stride], valid[::stride]
    count = valid.sum()
    u, a_pi, logp = act(actor, obs, eps_pi)
    qk = q(critic1, obs, a_pi).mean(-1)  # [2, B]
    kmin = np.argmin(qk, axis=0)
    dq_da = critic1["w"][kmin, S:, :].mean(-1)  # [B, D]
    dlogp_du = 2 * np.tanh(u)  # of -sum log(1 - tanh(u)^2)
    dl_du = (alpha * dlogp_du - dq_da * (1 - np.tanh(u) ** 2)) * (valid / count)[:, None]
    std = np.exp(actor["log_std"])
    g_m = obs.T @ dl_du
    g_ls = (dl_du * std * eps_pi).sum(0) - alpha * (valid / count).sum() * np.ones(D)
    actor1 = {
        "m": actor["m"] + adam_first_step(g_m, H["actor_lr"]),
        "log_std": actor["log_std"] + adam_first_step(g_ls, H["actor_lr"]),
    }
    actor_loss = ((alpha * logp - qk.min(0)) * valid).sum() / count
    # temperature: J = E[-alpha (log pi + H)] w.r.t. log alpha
    g_la = -(alpha * (logp + H["target_entropy"]) * valid).sum() / count
    log_alpha1 = math.log(alpha) + adam_first_step(g_la, H["alpha_lr"])
    target1 = jax.tree.map(lambda n, o: H["tau"] * n + (1 - H["tau"]) * o, critic1, target)

    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), b, rtol=2e-4, atol=2e-5)  # noqa: E731
    close(m["critic_loss"], critic_loss)  # the twins' losses summed
    close(m["actor_loss"], actor_loss)
    close(m["entropy"], -(logp * valid).sum() / count)
    for name in ("w", "b"):
        close(ls1.critic[name], critic1[name])
        close(ls1.target_critic[name], target1[name])
    for name in ("m", "log_std"):
        close(ls1.actor[name], actor1[name])
    close(ls1.log_alpha, log_alpha1)
    assert int(ls1.num_updates) == 1 and float(m["finite"]) == 1.0


def test_policy_delay_and_gradient_clipping_take_effect():
    """policy_delay 2: the actor and alpha move on updates 0, 2, ..., not 1; max_grad_norm
    clips the gradient Adam sees (its first step is then the clipped direction's sign)."""
    rng = np.random.default_rng(1)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    batch = Transition(
        obs=f32(rng.normal(size=(B, S))), action=f32(np.tanh(rng.normal(size=(B, D)))),
        reward=f32(rng.normal(size=B)), next_obs=f32(rng.normal(size=(B, S))),
        terminated=f32(np.zeros(B)), valid=f32(np.ones(B)),
    )  # fmt: skip

    def learner(**kw):
        base = dict(algo=ALGOS["fpdrl"], actor=linear_actor(), critic=linear_critic(),
                    distributional=True, max_grad_norm=None, policy_delay=2, all_reduce=lambda x: x,
                    batch_keys=lambda k: jax.random.split(k, B))  # fmt: skip
        return U.Learner(**{**base, **kw})

    h = U.make_hyper(H)
    lr = learner()
    ls = U.init_learner(lr, h, jax.random.PRNGKey(1), jax.random.PRNGKey(2), S, D)
    step = jax.jit(lambda ls, k: U.update(lr, h, ls, batch, batch.obs, batch.next_obs, k))
    ls1, m1 = step(ls, jax.random.PRNGKey(4))
    ls2, m2 = step(ls1, jax.random.PRNGKey(5))
    moved = lambda a, b: not np.allclose(np.asarray(a["m"]), np.asarray(b["m"]))  # noqa: E731
    assert moved(ls.actor, ls1.actor) and not moved(ls1.actor, ls2.actor)
    assert float(m2["actor_loss"]) == 0.0 and float(ls2.log_alpha) == float(ls1.log_alpha)
    assert not np.allclose(ls1.critic["w"], ls2.critic["w"])  # the critic steps every update

    # the same delay, swept (a traced Hyper leaf): the same updates
    traced = learner(policy_delay=None)
    h2 = U.make_hyper({**H, "policy_delay": 2})
    step_t = jax.jit(lambda ls, k: U.update(traced, h2, ls, batch, batch.obs, batch.next_obs, k))
    t2, _ = step_t(step_t(ls, jax.random.PRNGKey(4))[0], jax.random.PRNGKey(5))
    for a, b in zip(jax.tree.leaves(t2), jax.tree.leaves(ls2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)

    clipped = learner(max_grad_norm=1e-3, policy_delay=1)
    ls_c = U.init_learner(clipped, h, jax.random.PRNGKey(1), jax.random.PRNGKey(2), S, D)
    c1, mc = jax.jit(lambda ls: U.update(clipped, h, ls, batch, batch.obs, batch.next_obs,
                                         jax.random.PRNGKey(4)))(ls_c)  # fmt: skip
    free, _ = jax.jit(lambda ls: U.update(learner(policy_delay=1), h, ls, batch, batch.obs,
                                          batch.next_obs, jax.random.PRNGKey(4)))(ls)  # fmt: skip
    # Adam normalises a single step, so clipping shows in its second moment, not the step
    assert float(mc["critic_grad_norm"]) > 1e-3  # logged before clipping
    nu_c = np.asarray(optax.tree_utils.tree_get(c1.critic_opt, "nu")["w"])
    nu_f = np.asarray(optax.tree_utils.tree_get(free.critic_opt, "nu")["w"])
    assert nu_c.max() < nu_f.max() and nu_c.max() <= (1 - 0.999) * 1e-6 + 1e-12


def test_exact_policy_log_prob_feeds_the_actor_and_temperature_but_not_the_target():
    """--actor-log-prob exact: the actor's and temperature's losses take `sample_exact`'s
    density, the critic's target `sample`'s (here an estimate off by a smooth term)."""
    exact = linear_actor()

    def estimate(p, obs, keys):
        a, logp = exact.sample(p, obs, keys)
        return a, logp + 0.7 * jnp.sum(a, -1)

    gamed = exact._replace(sample=estimate, exact_log_prob=False)
    soft = ALGOS["fpdrl"]
    learner = lambda actor, flag: U.Learner(  # noqa: E731
        algo=soft, actor=actor, critic=linear_critic(), distributional=True, max_grad_norm=None,
        policy_delay=1, all_reduce=lambda x: x, batch_keys=lambda k: jax.random.split(k, B),
        exact_policy_log_prob=flag,
    )  # fmt: skip
    rng = np.random.default_rng(1)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    obs, next_obs = f32(rng.normal(size=(B, S))), f32(rng.normal(size=(B, S)))
    batch = Transition(obs=obs, action=f32(np.tanh(rng.normal(size=(B, D)))),
                       reward=f32(rng.normal(size=B)), next_obs=next_obs,
                       terminated=f32(np.zeros(B)), valid=f32(np.ones(B)))  # fmt: skip
    h = U.make_hyper(H)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    ls = U.init_learner(learner(exact, False), h, k1, k2, S, D)
    key, count = jax.random.PRNGKey(4), jnp.float32(B)

    def critic(actor, flag):
        return soft.critic_step(learner(actor, flag), h, ls, obs, next_obs, batch, count, key)

    def policy(actor, flag):
        return soft.policy_step(learner(actor, flag), h, ls, obs, batch.valid, count, key)

    same = lambda a, b: jax.tree.map(np.testing.assert_array_equal, a, b)  # noqa: E731
    same(critic(gamed, True)[0].critic, critic(gamed, False)[0].critic)  # the target: `sample`
    (p_flag, m_flag), (p_exact, m_exact) = policy(gamed, True), policy(exact, False)
    same((p_flag.actor, p_flag.log_alpha), (p_exact.actor, p_exact.log_alpha))
    assert (m_flag["entropy"], m_flag["alpha_loss"]) == (m_exact["entropy"], m_exact["alpha_loss"])
    p_est, m_est = policy(gamed, False)  # without the flag the estimate drives both
    assert float(m_est["entropy"]) != float(m_exact["entropy"])
    assert float(m_est["alpha_loss"]) != float(m_exact["alpha_loss"])  # (Adam's first step: lr)
    assert not np.allclose(critic(exact, False)[0].critic["w"], critic(gamed, False)[0].critic["w"])
