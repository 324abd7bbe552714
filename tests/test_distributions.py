"""scarlib's Categorical against torch's: the same log-probabilities, entropy, gradients, probabilities and mode."""

from __future__ import annotations

import pytest
import torch

from scarlib.algorithms.distributions import Categorical


def _logits(kind: str) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(40, 7, 9, generator=gen, dtype=torch.float64)
    if kind == "wide":  # probabilities down to e^-60 next to ~1
        logits = logits * 20
    elif kind == "masked":  # some actions impossible, as a masked policy gives
        logits[..., :3] = torch.where(logits[..., :3] > 0.5, float("-inf"), logits[..., :3])
    return logits


def _analytic_gradient(logits, action, w_log_prob, w_entropy) -> torch.Tensor:
    """d/d logits of sum(w_log_prob * log p[action]) + sum(w_entropy * H), by hand:
    d log p_a / d l_j = [j = a] - p_j and dH / d l_j = -p_j (log p_j + H), where a masked action (p_j = 0) adds 0."""
    p = torch.softmax(logits, -1)
    log_p = torch.where(p > 0, p.log(), torch.zeros_like(p))
    entropy = -(p * log_p).sum(-1, keepdim=True)
    onehot = torch.nn.functional.one_hot(action, logits.shape[-1]).to(logits.dtype)
    return w_log_prob.unsqueeze(-1) * (onehot - p) - w_entropy.unsqueeze(-1) * p * (log_p + entropy)


@pytest.mark.parametrize("kind", ["plain", "wide", "masked"])
def test_log_prob_entropy_and_their_gradients_match_torch(kind: str) -> None:
    logits = _logits(kind)
    gen = torch.Generator().manual_seed(1)
    # actions the policy can take (a masked one has log-probability -inf in both)
    action = torch.distributions.Categorical(logits=logits).sample().long()
    w_log_prob, w_entropy = torch.randn(2, 40, 7, generator=gen, dtype=torch.float64)
    results = []
    for cls in (torch.distributions.Categorical, Categorical):
        x = logits.clone().requires_grad_()
        dist = cls(logits=x)
        log_prob, entropy = dist.log_prob(action), dist.entropy()
        ((log_prob * w_log_prob).sum() + (entropy * w_entropy).sum()).backward()
        results.append(
            {"log_prob": log_prob, "entropy": entropy, "grad": x.grad, "probs": dist.probs, "mode": dist.mode}
        )
    ref, got = results
    for key in ref:
        assert torch.isfinite(got[key]).all(), key
        if key != "grad" or kind != "masked":  # torch's own gradient is NaN there (clamped -inf times p)
            torch.testing.assert_close(got[key].detach(), ref[key].detach(), rtol=1e-12, atol=1e-12, msg=key)
    expected = _analytic_gradient(logits, action, w_log_prob, w_entropy)
    torch.testing.assert_close(got["grad"], expected, rtol=1e-10, atol=1e-12)


def test_log_prob_of_a_sample_shaped_value_broadcasts_like_torch() -> None:
    logits = _logits("plain")
    value = torch.randint(9, (5, 40, 7))  # five samples of the whole batch
    ref = torch.distributions.Categorical(logits=logits).log_prob(value)
    torch.testing.assert_close(Categorical(logits=logits).log_prob(value), ref, rtol=1e-12, atol=1e-12)


def test_an_action_outside_the_support_is_refused_under_validation() -> None:
    dist = Categorical(logits=torch.zeros(4, 3), validate_args=True)
    with pytest.raises(ValueError, match="support"):
        dist.log_prob(torch.tensor([0, 1, 2, 3]))


def test_sampling_follows_the_probabilities() -> None:
    # 200,000 draws from one distribution: each frequency within 5 standard errors of its probability
    logits = torch.tensor([2.0, 0.0, -1.0, 0.5])
    torch.manual_seed(0)
    draws = Categorical(logits=logits.expand(200_000, 4)).sample()
    freq = torch.bincount(draws, minlength=4).double() / draws.numel()
    p = torch.softmax(logits.double(), -1)
    assert ((freq - p).abs() < 5 * (p * (1 - p) / draws.numel()).sqrt()).all()


def test_expand_and_probs_behave_as_in_torch() -> None:
    logits = _logits("plain")[0]  # [7, 9]
    dist = Categorical(logits=logits).expand(torch.Size([3, 7]))
    assert isinstance(dist, Categorical) and dist.batch_shape == (3, 7)
    ref = torch.distributions.Categorical(logits=logits).expand(torch.Size([3, 7]))
    value = torch.randint(9, (3, 7))
    torch.testing.assert_close(dist.log_prob(value), ref.log_prob(value), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dist.entropy(), ref.entropy(), rtol=1e-12, atol=1e-12)
    probs = torch.softmax(logits, -1)  # given probabilities, as torch's: the positional argument means probs
    torch.testing.assert_close(Categorical(probs).entropy(), torch.distributions.Categorical(probs).entropy())
    with pytest.raises(ValueError, match="Either `probs` or `logits`"):
        Categorical(probs=probs, logits=logits)


def test_second_derivatives_match_torch() -> None:
    """A Hessian-vector product of the entropy plus the log-probability, through each class's autograd graph."""
    logits = _logits("plain")
    action = torch.distributions.Categorical(logits=logits).sample()
    direction = torch.randn(logits.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    products = []
    for cls in (torch.distributions.Categorical, Categorical):
        x = logits.clone().requires_grad_()
        dist = cls(logits=x)
        (grad,) = torch.autograd.grad((dist.entropy() + dist.log_prob(action)).sum(), x, create_graph=True)
        products.append(torch.autograd.grad((grad * direction).sum(), x)[0])
    torch.testing.assert_close(products[1], products[0], rtol=1e-10, atol=1e-12)


def test_a_deterministic_actor_takes_the_argmax_without_a_fallback_warning() -> None:
    import warnings

    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import ProbabilisticActor

    actor = ProbabilisticActor(
        TensorDictModule(torch.nn.Identity(), in_keys=["x"], out_keys=["logits"]),
        in_keys=["logits"],
        distribution_class=Categorical,
    )
    logits = _logits("masked").float()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # tensordict warns when it falls back on the mode
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = actor(TensorDict({"x": logits}, batch_size=logits.shape[:-1]))["action"]
    assert torch.equal(action, logits.argmax(-1))


@pytest.mark.parametrize(
    ("rows", "actions"),
    [
        pytest.param(4003, 8, id="8-actions"),  # the 8 x 8 register tiles, then a scalar tail of 3 rows
        pytest.param(1001, 9, id="9-actions"),  # gathered tiles
        pytest.param(37, 3, id="3-actions"),
        pytest.param(21, 70, id="70-actions"),  # wider than the tiles: the scalar loop
    ],
)
@pytest.mark.parametrize("kind", ["plain", "wide", "masked"])
@pytest.mark.parametrize("threads", [1, 2])
def test_the_compiled_pass_matches_the_analytic_values_and_gradient(rows, actions, kind, threads) -> None:
    """``compiled=True`` in float32 against float64 by hand: log-probabilities, entropy, and the gradient of a
    weighted sum of both (the PPO loss's shape); the same input twice gives the same bits."""
    from _kernel import kernel_or_skip

    kernel_or_skip(True)
    gen = torch.Generator().manual_seed(3)
    logits = torch.randn(rows, actions, generator=gen, dtype=torch.float64)
    if kind == "wide":
        logits = logits * 20
    elif kind == "masked":
        logits[:, :2] = torch.where(logits[:, :2] > 0.5, float("-inf"), logits[:, :2])
    logits = logits.float().double()  # values float32 holds exactly
    action = torch.multinomial(torch.softmax(logits, -1), 1, generator=gen).squeeze(-1)
    w_log_prob, w_entropy = torch.randn(2, rows, generator=gen, dtype=torch.float64)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        runs = []
        for _ in range(2):
            x = logits.float().requires_grad_()
            dist = Categorical(logits=x, compiled=True)
            log_prob, entropy = dist.log_prob(action), dist.entropy()
            ((log_prob * w_log_prob.float()).sum() + (entropy * w_entropy.float()).sum()).backward()
            runs.append((dist.logits.detach(), log_prob.detach(), entropy.detach(), x.grad))
    finally:
        torch.set_num_threads(previous)
    for ours, again in zip(*runs, strict=True):
        assert torch.equal(ours, again)
    log_p, log_prob, entropy, grad = runs[0]
    p = torch.softmax(logits, -1)
    expected_log_p = torch.log_softmax(logits, -1)
    finite = torch.isfinite(expected_log_p)
    assert torch.equal(torch.isfinite(log_p), finite)  # a masked action stays impossible (-inf)
    torch.testing.assert_close(log_p.double()[finite], expected_log_p[finite], rtol=0, atol=2e-5)
    expected_log_prob = expected_log_p.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(log_prob.double(), expected_log_prob, rtol=0, atol=2e-5)
    expected_entropy = -(p * torch.where(finite, expected_log_p, 0)).sum(-1)
    torch.testing.assert_close(entropy.double(), expected_entropy, rtol=0, atol=1e-5)
    expected_grad = _analytic_gradient(logits, action, w_log_prob, w_entropy)
    assert torch.isfinite(grad).all()
    torch.testing.assert_close(grad.double(), expected_grad, rtol=0, atol=1e-5 * expected_grad.abs().max().item())


def test_the_compiled_pass_stands_aside_where_it_does_not_apply() -> None:
    """float64 logits, or float32 under a Python dispatch mode (the bench's FLOP counter, fake tensors), whose ops
    must all reach the mode: torch's ops, the same bits as ``compiled=False``."""
    from scarlib.runtime.bench import MatmulFlopCounter

    for logits in (_logits("plain"), _logits("plain").float()):
        with MatmulFlopCounter():
            dists = [Categorical(logits=logits, compiled=compiled) for compiled in (False, True)]
        for get in (lambda d: d.logits, lambda d: d.entropy()):
            assert torch.equal(get(dists[1]), get(dists[0]))
    assert torch.equal(
        Categorical(logits=_logits("plain"), compiled=True).logits, torch.log_softmax(_logits("plain"), -1)
    )


def test_the_compiled_log_prob_refuses_an_action_outside_the_support() -> None:
    from _kernel import kernel_or_skip

    kernel_or_skip(True)
    dist = Categorical(logits=torch.zeros(4, 3), compiled=True)
    assert torch.equal(dist.log_prob(torch.tensor([0, 2, 1, 0])), torch.full((4,), -torch.tensor(3.0).log()))
    with pytest.raises(RuntimeError, match=r"action 3 out of range \[0, 3\)"):
        dist.log_prob(torch.tensor([0, 1, 2, 3]))
