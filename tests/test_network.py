"""The growing DeepSDF decoder."""

import pytest
import torch

from core.network import SDFNetwork
from core.schedule import NetworkSettings


def test_default_is_deepsdf_size():
    net = SDFNetwork(NetworkSettings())
    n = sum(p.numel() for p in net.parameters())
    assert 1.80e6 < n < 1.88e6  # about 1.84 M, REFERENCE.md
    assert net.hidden[3].weight.shape[0] == 512 - 3  # room for the re-concatenated input
    assert net.hidden[4].weight.shape[1] == 512


@pytest.mark.parametrize("layers", [6, 7, 8])
def test_fade_in_at_alpha_zero_is_the_smaller_network(layers):
    torch.manual_seed(0)
    net = SDFNetwork(NetworkSettings(width=64)).eval()
    x = torch.rand(500, 3) * 2 - 1
    with torch.no_grad():
        before = net(x, layers - 1)
        at_zero = net(x, layers, alpha=0.0)
        halfway = net(x, layers, alpha=0.5)
        plain = net(x, layers, alpha=1.0)
    assert torch.allclose(before, at_zero, atol=1e-6)
    assert not torch.allclose(before, plain, atol=1e-4)
    # Linear in alpha before the ReLU: halfway lies strictly between the two ends somewhere.
    assert not torch.allclose(halfway, before, atol=1e-5)


def test_inactive_layers_get_no_gradient():
    net = SDFNetwork(NetworkSettings(width=32))
    net(torch.rand(10, 3), 5).sum().backward()
    assert all(p.grad is None for p in net.hidden[5].parameters())
    assert all(p.grad is not None for p in net.hidden[4].parameters())


def test_output_range_and_latent():
    net = SDFNetwork(NetworkSettings(width=32, latent_size=4))
    y = net(torch.rand(7, 3) * 4 - 2)
    assert y.shape == (7,) and (y.abs() < 1).all()
    assert net.latent is not None and net.latent.shape == (4,)


def test_a_latent_code_trains_as_the_official_code_trains_it():
    from core.samples import sample_sdf
    from core.schedule import apply_overrides, load_preset
    from core.shapes import builtin_mesh
    from core.trainer import CODE_BOUND, LATENT_LR, Trainer

    from .helpers import TINY

    schedule = apply_overrides(load_preset(TINY), [
        "network.latent_size=8", "sampling.points=4000", "training.batch=512",
        "training.lr_decay_every=3", "stages.steps=4"])
    samples = sample_sdf(builtin_mesh("builtin:sphere"), schedule.sampling, seed=0)
    trainer = Trainer(samples, schedule, device="cpu", seed=0)
    with torch.no_grad():
        trainer.net.latent.fill_(5.0)  # far outside the code's ball
    list(trainer.run())
    # Projected back into the ball after every step; its own learning rate, halved with the
    # network's: every 3 steps, as the last step began.
    assert float(trainer.net.latent.detach().norm()) <= CODE_BOUND + 1e-6
    network, latent = trainer.optimizer.param_groups
    assert latent["params"] == [trainer.net.latent]
    decay = 0.5 ** ((schedule.total_steps - 1) // 3)
    assert latent["lr"] == pytest.approx(LATENT_LR * decay)
    assert network["lr"] == pytest.approx(schedule.training.lr * decay)
    assert not any(p is trainer.net.latent for p in network["params"])
