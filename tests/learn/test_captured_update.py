"""The sync-free update (learn.captured_update) against the eager one, on the CPU (the CUDA graph replays the same
step; the GPU benchmark compares the two there)."""

import copy
import dataclasses

import pytest
import torch

from learn.captured_update import CapturedUpdate, adapted_learning_rate
from learn.ppo import PPO, PPOConfig, adapt_learning_rate, build_policy
from tests.learn.test_ppo import filled_storage


def twin_ppos(cfg: PPOConfig, updates_before: int = 0) -> tuple[PPO, PPO]:
    """Two PPOs with identical policies, Adam states and generators (after ``updates_before`` eager updates)."""
    torch.manual_seed(3)
    a = PPO(build_policy(3, 2, cfg), cfg, torch.Generator().manual_seed(1))
    for _ in range(updates_before):
        a.update(filled_storage())
    b = PPO(copy.deepcopy(a.policy), cfg, torch.Generator())
    b.generator.set_state(a.generator.get_state())
    b.optimizer.load_state_dict(
        copy.deepcopy(a.optimizer.state_dict())
    )  # not shared: its tensors are the originals
    b.learning_rate = a.learning_rate
    return a, b


@pytest.mark.parametrize("updates_before", [0, 1])
def test_captured_update_matches_the_eager_update(updates_before):
    """Same losses, learning rate, parameters and generator draws as PPO.update -- from a fresh Adam and from one
    that has stepped before (its state taken over in place)."""
    cfg = PPOConfig(num_epochs=3, num_minibatches=2, actor_hidden=[8], critic_hidden=[8], desired_kl=1e-4)
    eager, resident = twin_ppos(cfg, updates_before)
    captured = CapturedUpdate(resident, capture=False)
    for _ in range(2):
        want = eager.update(filled_storage())
        got = captured.update(filled_storage())
        for k in want:
            assert got[k] == pytest.approx(want[k], rel=1e-5, abs=1e-7), k
    assert want["learning_rate"] != cfg.learning_rate  # the adaptive schedule moved it, the same way in both
    for p, q in zip(eager.policy.parameters(), resident.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    assert torch.equal(eager.generator.get_state(), resident.generator.get_state())


class CriticProbe:
    """Grad-step hooks that record the critic's value of a fixed observation before and after every step (what
    the CL-Buffer's projection step reads)."""

    def __init__(self):
        self.obs = torch.linspace(-1.0, 1.0, 6).reshape(2, 3)
        self.seen: list[tuple[str, torch.Tensor]] = []

    def before_grad_step(self, ppo):
        self.seen.append(("before", ppo.policy.evaluate(self.obs).detach().clone()))

    def after_grad_step(self, ppo):
        self.seen.append(("after", ppo.policy.evaluate(self.obs).detach().clone()))


def test_grad_step_hooks_see_the_same_steps_as_in_the_eager_update():
    cfg = PPOConfig(num_epochs=2, num_minibatches=2, actor_hidden=[8], critic_hidden=[8])
    eager, resident = twin_ppos(cfg)
    probes = CriticProbe(), CriticProbe()
    eager.update(filled_storage(), probes[0])
    CapturedUpdate(resident, capture=False).update(filled_storage(), probes[1])
    assert [k for k, _ in probes[0].seen] == ["before", "after"] * 4
    assert [k for k, _ in probes[1].seen] == [k for k, _ in probes[0].seen]
    for (_, a), (_, b) in zip(*(p.seen for p in probes), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(probes[0].seen[0][1], probes[0].seen[1][1])  # the step moved the critic


def test_a_non_finite_minibatch_leaves_the_state_of_the_step_before(monkeypatch):
    """A NaN loss in the third minibatch: FloatingPointError, and policy + Adam exactly where the eager update
    stops (after two steps), not where the later minibatches would have taken them."""
    cfg = PPOConfig(num_epochs=2, num_minibatches=3, actor_hidden=[8], critic_hidden=[8], desired_kl=1e-4)
    eager, resident = twin_ppos(cfg)
    captured = CapturedUpdate(resident, capture=False)
    for ppo in (eager, resident):
        original, calls = ppo.minibatch_losses, []

        def poisoned(batch, original=original, calls=calls):
            calls.append(1)
            loss, stats = original(batch)
            return (loss * float("nan") if len(calls) == 3 else loss), stats

        monkeypatch.setattr(ppo, "minibatch_losses", poisoned)
    with pytest.raises(FloatingPointError):
        eager.update(filled_storage())
    with pytest.raises(FloatingPointError):
        captured.update(filled_storage())
    assert eager.learning_rate < cfg.learning_rate  # adapted by the two good minibatches
    assert resident.learning_rate == pytest.approx(eager.learning_rate, rel=1e-6)
    for p, q in zip(eager.policy.parameters(), resident.policy.parameters(), strict=True):
        assert torch.isfinite(q).all()
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for p, q in zip(eager.policy.parameters(), resident.policy.parameters(), strict=True):
        se, sr = eager.optimizer.state[p], resident.optimizer.state[q]
        assert float(se["step"]) == float(sr["step"]) == 2.0
        torch.testing.assert_close(se["exp_avg_sq"], sr["exp_avg_sq"], rtol=1e-5, atol=1e-9)


def test_device_learning_rate_rule_is_the_eager_rule():
    cfg = PPOConfig(desired_kl=0.01, lr_min=1e-5, lr_max=1e-2)
    for lr in (1e-5, 1e-3, 9e-3):
        for kl in (0.0, 0.001, 0.0049, 0.005, 0.01, 0.02, 0.021, 1.0):
            got = adapted_learning_rate(torch.tensor(lr, dtype=torch.float64), torch.tensor(kl), cfg)
            assert float(got) == pytest.approx(adapt_learning_rate(lr, kl, cfg), rel=1e-12), (lr, kl)


def test_a_checkpoint_of_the_captured_update_loads_back_into_the_eager_form():
    """Saved while captured (lr a tensor): load_optimizer gives a float lr and host step counts, and the eager
    update continues from it as it continues from the eager twin."""
    cfg = PPOConfig(num_epochs=1, num_minibatches=2, actor_hidden=[8], critic_hidden=[8])
    eager, resident = twin_ppos(cfg)
    CapturedUpdate(resident, capture=False).update(filled_storage())
    eager.update(filled_storage())
    state = copy.deepcopy(resident.optimizer.state_dict())
    assert isinstance(state["param_groups"][0]["lr"], torch.Tensor)
    resident.load_optimizer(state, resident.learning_rate)
    assert resident.captured is None
    group = resident.optimizer.param_groups[0]
    assert isinstance(group["lr"], float) and group["capturable"] is False
    assert all(st["step"].device.type == "cpu" for st in resident.optimizer.state.values())
    want, got = eager.update(filled_storage()), resident.update(filled_storage())
    assert got["value_loss"] == pytest.approx(want["value_loss"], rel=1e-5)


def test_capture_needs_cuda():
    cfg = PPOConfig(actor_hidden=[8], critic_hidden=[8])
    ppo = PPO(build_policy(3, 2, cfg), cfg, torch.Generator())
    with pytest.raises(ValueError, match="CUDA graph needs the policy on CUDA"):
        CapturedUpdate(ppo, capture=True)


def test_a_failed_capture_falls_back_to_the_eager_update(monkeypatch, capsys):
    """The graph is the default on CUDA: when its capture fails (before any step), this update and every later one
    run eagerly -- the same numbers as an eager PPO -- with Adam back in its eager form and a note."""
    import learn.captured_update as cu
    from learn.graph_capture import CaptureFailed

    class FailingCapture:
        def __init__(self, ppo, capture):
            for group in ppo.optimizer.param_groups:  # what a real capture leaves before it fails
                group["lr"], group["capturable"] = torch.tensor(group["lr"]), True

        def update_steps(self, storage, hooks=None):  # fails at its first step, as a real capture would
            raise CaptureFailed("RuntimeError: capture refused")
            yield

    cfg = PPOConfig(num_epochs=2, num_minibatches=2, actor_hidden=[8], critic_hidden=[8], cuda_graph=True)
    eager, graphed = twin_ppos(cfg)
    eager.cfg = dataclasses.replace(cfg, cuda_graph=False)
    monkeypatch.setattr(cu, "CapturedUpdate", FailingCapture)
    monkeypatch.setattr(PPO, "_use_graph", lambda self: self.cfg.cuda_graph and self.graph_failed is None)
    for _ in range(2):
        assert graphed.update(filled_storage()) == pytest.approx(eager.update(filled_storage()))
    assert graphed.graph_failed == "RuntimeError: capture refused"
    assert all(isinstance(g["lr"], float) and not g["capturable"] for g in graphed.optimizer.param_groups)
    assert capsys.readouterr().out.count("update runs eagerly") == 1
    for p, q in zip(eager.policy.parameters(), graphed.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q)


def test_step_guard_keeps_a_good_step_and_undoes_a_bad_one_bit_for_bit():
    """Two dtypes (two groups), a 0-dim tensor among them: a rejected step that wrote NaN and inf comes back as
    saved, exactly; an accepted one stays."""
    from learn.graph_capture import StepGuard

    g = torch.Generator().manual_seed(0)
    tensors = [torch.randn(3, 4, generator=g), torch.tensor(7.0), torch.randn(5, generator=g).double()]
    before = [t.clone() for t in tensors]
    guard = StepGuard(tensors)
    assert len(guard.groups) == 2
    guard.save()
    for t in tensors:
        t.fill_(float("nan"))
    tensors[0][0, 0] = float("inf")
    guard.keep_if(torch.tensor(False))
    assert all(torch.equal(t, b) for t, b in zip(tensors, before, strict=True))
    guard.save()
    for t in tensors:
        t.add_(1.0)
    guard.keep_if(torch.tensor(True))
    assert all(torch.equal(t, b + 1.0) for t, b in zip(tensors, before, strict=True))
