"""The DeepSDF decoder, grown layer by layer with a residual fade-in.

All ``depth`` hidden layers exist from the start; a forward pass uses the first
``active_layers`` of them and the shared output layer. Inactive layers are outside the
graph, so they get no gradient and their Adam state starts when they first take part,
as in the official code.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn
from torch.nn.utils.parametrizations import weight_norm

from .device import autocast
from .dropout import relu_dropout
from .schedule import NetworkSettings


class SDFNetwork(nn.Module):
    def __init__(self, settings: NetworkSettings) -> None:
        super().__init__()
        self.settings = settings
        width, depth, skip = settings.width, settings.depth, settings.skip_layer
        in_dim = 3 + settings.latent_size
        self.in_dim = in_dim
        # One shape needs no latent code; with latent_size > 0 it is a learned input, drawn
        # from N(0, 0.1²) as the official training code draws its codes.
        self.latent = (nn.Parameter(torch.randn(settings.latent_size) * 0.1)
                       if settings.latent_size else None)
        hidden = []
        for i in range(depth):
            fan_in = in_dim if i == 0 else width
            # The layer before the skip leaves room for the input concatenated after it,
            # so every hidden layer is `width` wide (DeepSDF's layout).
            fan_out = width - in_dim if skip and i + 1 == skip else width
            layer = nn.Linear(fan_in, fan_out)
            hidden.append(weight_norm(layer) if settings.weight_norm else layer)
        self.hidden = nn.ModuleList(hidden)
        self.output = nn.Linear(width, 1)
        # The loss clamps predictions to ±δ, and a clamped prediction has no gradient: a
        # default bias (up to ±1/√width) can start the whole field beyond δ, where training
        # never begins. A zero bias starts it at the zero level, inside the clamp.
        nn.init.zeros_(self.output.bias)

    def forward(self, xyz: torch.Tensor, active_layers: int | None = None,
                alpha: float = 1.0) -> torch.Tensor:
        """SDF at ``xyz`` (M, 3); with ``alpha < 1`` the last active layer is fading in."""
        active = self.settings.depth if active_layers is None else active_layers
        inputs = xyz
        if self.latent is not None:
            inputs = torch.cat([self.latent.to(xyz.dtype).expand(len(xyz), -1), xyz], dim=1)
        x = inputs
        skip = self.settings.skip_layer
        for i in range(active):
            if skip and i == skip:
                # In x's dtype: a bf16 x and fp32 inputs would make an fp32 copy of the
                # batch that autocast then converts back, and the layer rounds them anyway.
                x = torch.cat([x, inputs.to(x.dtype)], dim=1)
            y = self._first_layer(x) if i == 0 else self.hidden[i](x)
            if i == active - 1 and alpha < 1.0:
                # x is already a ReLU output, so at alpha = 0 this layer is the identity and
                # the grown network computes exactly what the smaller one did (its dropout
                # aside, which in training drops from x too, as the official code's does).
                y = (1.0 - alpha) * x + alpha * y
            x = self._activate(y)
        return torch.tanh(self.output(x)).squeeze(1)

    def _activate(self, y: torch.Tensor) -> torch.Tensor:
        return relu_dropout(y, self.settings.dropout, self.training)

    def _first_layer(self, x: torch.Tensor) -> torch.Tensor:
        # Under bf16 autocast the coordinates themselves would be rounded to ~0.004, half a
        # voxel at 256³; this 3-input layer costs nothing in fp32 and keeps them exact.
        with torch.autocast(x.device.type, enabled=False):
            return self.hidden[0](x.float())


def sdf_field(net: SDFNetwork, layers: int, device: torch.device,
              precision: str = "fp32") -> Callable[[torch.Tensor], torch.Tensor]:
    """``net`` as a plain SDF of points (M, 3) → (M,), in eval mode, for extraction."""
    net.eval()

    def sdf(points: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode(), autocast(device, precision):
            return net(points, layers).float()

    return sdf
