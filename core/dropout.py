"""``dropout(relu(y), p)`` in one pass over ``y``, for the trainer's hidden layers.

On a CPU torch's dropout spends longer drawing its Bernoulli mask than the layer's matmul
takes (0.13 s against 0.09 s at 16384×512 on two cores), and ReLU then dropout then the
mask's conversion to ``y``'s dtype are five more passes over memory. Here one numba kernel
reads ``y`` and writes the scaled mask (``1/(1-p)`` where kept, else 0) in ``y``'s dtype, and
the layer's output is ``y * mask``: with bf16 autocast the step went from 0.40 to 0.32 s
(8×512, batch 16384, two AMX cores; ``./dev bench --only training``). One mask kept for
backward serves both the ReLU and the dropout. Elsewhere (CUDA, other dtypes) torch makes
the same mask from 16 random bits per element of 64-bit draws, still cheaper than its own
dropout.

Sixteen random bits decide each element: kept when they are at least ``round(p·65536)``,
so P(dropped) = p to within 1.5e-5. The kernel's bits are a counter-based hash (splitmix64)
of one seed drawn from torch's generator: ``torch.manual_seed`` makes a fit repeatable, and
the mask does not depend on how many threads draw it.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

# bf16 bit patterns, read as int16: the positive finite values are 1..0x7F80 (+inf); NaNs
# above, negative values below zero.
_BF16_POSITIVE_TOP = 0x7F80
_BLOCK = 4096  # elements per parallel task: 1024 draws of 64 bits


def relu_dropout(y: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``dropout(relu(y), p)`` with torch's distribution; ``y`` must be a fresh result
    nothing else reads (a layer's output): without autograd and dropout the ReLU works in
    place, one pass less over memory (5% of an extraction)."""
    if not training or p == 0.0:
        return torch.relu(y) if torch.is_grad_enabled() else y.relu_()
    return _ReluDropout.apply(y, p)


class _ReluDropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, y: torch.Tensor, p: float) -> torch.Tensor:
        mask = dropout_mask(y, p)
        ctx.save_for_backward(mask)
        return y * mask

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        (mask,) = ctx.saved_tensors
        return grad * mask, None


def dropout_mask(y: torch.Tensor, p: float) -> torch.Tensor:
    """``1/(1-p)`` where ``y > 0`` and the draw keeps the element, else 0, in ``y``'s dtype
    and shape (the scale rounded to that dtype, as torch's own multiply would)."""
    threshold = round(p * 65536)
    if threshold > 0xFFFF:  # p within 2**-17 of 1: no 16 bits reach it
        return torch.zeros_like(y)
    scale = torch.tensor(1.0 / (1.0 - p), dtype=y.dtype)
    if y.device.type == "cpu" and y.dtype in (torch.float32, torch.bfloat16):
        # The seed comes from torch's generator, so manual_seed governs this draw too.
        seed = np.uint64(torch.empty((), dtype=torch.int64).random_().item())
        source = y.detach().contiguous()  # numpy() refuses a tensor autograd tracks
        mask = torch.empty_like(source)
        values, written, top = source, mask, np.float32(np.inf)
        if y.dtype == torch.bfloat16:  # numba has no bf16: its bit patterns as int16
            values, written, scale = (t.view(torch.int16) for t in (source, mask, scale))
            top = np.int16(_BF16_POSITIVE_TOP)
        values, written = values.numpy().reshape(-1), written.numpy().reshape(-1)
        # Scalars of the arrays' own types: mixed with Python's, numba widens every element,
        # and the kernel ran 4-5× slower.
        _mask_kernel(values, seed, np.uint16(threshold), top, written.dtype.type(scale.item()),
                     written)
        return mask
    # The bounds matter: random_() without them never sets the top bit of an int64.
    bits = torch.empty((y.numel() + 3) // 4, dtype=torch.int64, device=y.device)
    bits.random_(-2**63, 2**63 - 1)
    keep = bits.view(torch.int16)[:y.numel()].view(y.shape) >= threshold - 32768
    keep &= y > 0
    return keep.to(y.dtype).mul_(scale.item())


@numba.njit(cache=True, inline="always")
def _splitmix64(x: np.uint64) -> np.uint64:
    # Every constant and shift is uint64: numba turns uint64 mixed with int64 into float64.
    z = x * np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True, parallel=True)
def _mask_kernel(y, seed, threshold, top, scale, mask):
    """mask[i] = scale where 0 < y[i] <= top and element i's 16 draw bits ≥ threshold."""
    n = y.shape[0]
    for b in numba.prange((n + _BLOCK - 1) // _BLOCK):
        start = b * _BLOCK
        count = min(_BLOCK, n - start)
        # Draws first, then one branch-free pass over the block: it vectorizes (2× faster).
        draws = np.empty(_BLOCK, np.uint16)
        words = draws.view(np.uint64)
        for d in range((count + 3) // 4):
            words[d] = _splitmix64(seed + np.uint64(start // 4 + d))
        # On the block's own slices: indexed from the whole arrays the loop did not vectorize.
        values, kept = y[start:start + count], mask[start:start + count]
        for k in range(count):
            v = values[k]
            kept[k] = scale * ((v > 0) & (v <= top) & (draws[k] >= threshold))
