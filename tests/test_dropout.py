"""ReLU and dropout in one pass: the CPU kernel (fp32, bf16) and torch's path (others)."""

import numba
import pytest
import torch

from core.dropout import dropout_mask, relu_dropout

# float32 and bfloat16 go through the numba kernel on a CPU; float64 takes torch's path,
# the one CUDA uses.
DTYPES = [torch.float32, torch.bfloat16, torch.float64]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p", [0.2, 0.5])
def test_relu_dropout_is_dropout_of_relu(p, dtype):
    torch.manual_seed(0)
    y = torch.randn(1000, 1001, dtype=dtype, requires_grad=True)  # not a multiple of 4
    out = relu_dropout(y, p)
    kept = out != 0
    # Where kept, exactly relu(y) times the scale in y's dtype, as torch's multiply gives.
    scale = torch.tensor(1 / (1 - p), dtype=dtype)
    assert out.dtype == dtype
    assert torch.equal(out[kept], (y[kept] * scale).detach())
    assert (y[kept] > 0).all()
    assert abs(kept.sum().item() / (y > 0).sum().item() - (1 - p)) < 0.005
    out.backward(torch.full_like(out, 3.0))
    assert torch.equal(y.grad, torch.where(kept, torch.tensor(3.0, dtype=dtype) * scale,
                                           torch.tensor(0.0, dtype=dtype)))


@pytest.mark.parametrize("dtype", DTYPES)
def test_relu_dropout_mask_is_unbiased_per_element(dtype):
    # Each draw gives four elements 16 bits each, so each of the four positions within a
    # draw must keep the same fraction.
    torch.manual_seed(1)
    kept = relu_dropout(torch.ones(400_000, 4, dtype=dtype), 0.2) != 0
    assert torch.allclose(kept.float().mean(0), torch.full((4,), 0.8), atol=0.005)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_kernel_keeps_no_nan_zero_or_negative(dtype):
    y = torch.tensor([float("nan"), 0.0, -0.0, -1.0, float("-inf"), float("inf"), 2.0] * 5000,
                     dtype=dtype)
    mask = dropout_mask(y, 0.2)
    kept = (mask != 0).view(5000, 7)
    assert not kept[:, :5].any()
    # +inf and 2.0 are positive: kept at about 1 - p.
    assert 0.75 < kept[:, 5:].float().mean().item() < 0.85


def test_kernel_mask_is_the_same_on_any_number_of_threads():
    y = torch.randn(300, 517)
    before = numba.get_num_threads()
    masks = []
    try:
        for threads in (1, numba.config.NUMBA_NUM_THREADS):
            numba.set_num_threads(threads)
            torch.manual_seed(4)
            masks.append(dropout_mask(y, 0.2))
    finally:
        numba.set_num_threads(before)
    assert torch.equal(*masks)


def test_mask_of_a_tensor_autograd_tracks():
    y = torch.randn(40, 50, requires_grad=True)
    mask = dropout_mask(y, 0.2)
    assert not mask.requires_grad and ((mask == 0) | (y > 0)).all()


def test_kernel_takes_a_non_contiguous_input():
    y = torch.randn(64, 80).t()
    torch.manual_seed(2)
    out = relu_dropout(y, 0.3)
    kept = out != 0
    assert torch.equal(out[kept], y[kept] * torch.tensor(1 / 0.7))
    assert 0.6 < kept.sum().item() / (y > 0).sum().item() < 0.8


def test_relu_dropout_off_is_relu_and_seeded_is_repeatable():
    y = torch.randn(50, 30)
    assert torch.equal(relu_dropout(y, 0.2, training=False), torch.relu(y))
    assert torch.equal(relu_dropout(y, 0.0), torch.relu(y))
    for dtype in DTYPES:
        torch.manual_seed(3)
        a = relu_dropout(y.to(dtype), 0.2)
        torch.manual_seed(3)
        assert torch.equal(a, relu_dropout(y.to(dtype), 0.2))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert relu_dropout(y.bfloat16(), 0.2).dtype == torch.bfloat16


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64],
                         ids=["kernel fp32", "kernel bf16", "torch path"])
def test_a_rate_within_2_to_the_minus_17_of_1_drops_everything(dtype):
    # Its threshold, 65536, is past every 16-bit draw (and would wrap to 0 as 16 bits).
    y = torch.rand(2_000_000, dtype=dtype) + 0.5
    assert not dropout_mask(y, 1 - 2**-18).any()
    # Threshold 65535: one draw in 65536 is kept, about 30 of these.
    assert 5 < dropout_mask(y, 1 - 2**-16).count_nonzero() < 80
