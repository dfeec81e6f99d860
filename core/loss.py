"""The curriculum loss: clamped L1 with surface tolerance ε (Eq. 5) and hard/semi-hard
sample weighting λ (Eq. 6), with the paper's Table 4 strategies as options."""

from __future__ import annotations

import torch

_DIRECTION = {"up": 1.0, "keep": 0.0, "down": -1.0}


def sgn(v: torch.Tensor) -> torch.Tensor:
    """The paper's sign: +1 for v ≥ 0, −1 otherwise (torch.sign gives 0 at 0)."""
    return torch.where(v >= 0, 1.0, -1.0).to(v.dtype)


def sample_classes(pred: torch.Tensor, target: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Masks (hard, semi_hard, easy) on clamped values.

    Eq. 6 raises a sample when sgn(s)·sgn(s − f) = +1: the prediction lies on the surface's
    side of the truth. Among those, a wrong sign is hard; the rest are semi-hard.
    """
    raised = sgn(target) * sgn(target - pred) > 0
    hard = sgn(pred) != sgn(target)
    return hard, raised & ~hard, ~raised


def sample_weights(pred: torch.Tensor, target: torch.Tensor, lam: float,
                   hard: str = "up", semi_hard: str = "up", easy: str = "down") -> torch.Tensor:
    """1 + λ for raised classes, 1 − λ for lowered ones, 1 for kept ones."""
    is_hard, is_semi, is_easy = sample_classes(pred, target)
    direction = (_DIRECTION[hard] * is_hard + _DIRECTION[semi_hard] * is_semi
                 + _DIRECTION[easy] * is_easy)
    return 1.0 + lam * direction.to(pred.dtype)


def curriculum_loss(pred: torch.Tensor, target: torch.Tensor, *, epsilon: float, lam: float,
                    delta: float = 0.1, hard: str = "up", semi_hard: str = "up",
                    easy: str = "down") -> torch.Tensor:
    """Mean of w · max(|clamp_δ(f) − clamp_δ(s)| − ε, 0) over the batch."""
    f = pred.float().clamp(-delta, delta)
    s = target.float().clamp(-delta, delta)
    loss = torch.relu((f - s).abs() - epsilon)
    if lam:
        # Weights are a curriculum signal, not something to differentiate through.
        loss = loss * sample_weights(f.detach(), s, lam, hard, semi_hard, easy)
    return loss.mean()
