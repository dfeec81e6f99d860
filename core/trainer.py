"""Train the network through a schedule's stages, reporting through events.

The trainer only trains: it yields plain-dict events (``stage_started``, ``progress``, and
the internal ``stage_trained``), and between stages the caller can read the current field
with :meth:`Trainer.field` (the pipeline extracts a mesh there).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import torch

from .device import autocast, keep_freed_memory, resolve_device, resolve_precision
from .errors import Cancelled, Diverged, learning_rate_note, stop_signalled
from .loss import curriculum_loss
from .network import SDFNetwork, sdf_field
from .samples import SampleSet
from .schedule import Schedule

PROGRESS_INTERVAL_S = 0.2
# A latent code (latent_size > 0) trains as the paper's official code trains it (DeepSDF's own
# differs): its own learning rate (decayed as the network's), a penalty on its size that
# ramps in over the first steps, and a projection back into the ball of radius CODE_BOUND
# after each step.
LATENT_LR = 1e-3
CODE_REG = 1e-4
CODE_REG_RAMP_STEPS = 100
CODE_BOUND = 1.0


class Trainer:
    network_class: type[SDFNetwork] = SDFNetwork  # the benchmark swaps in its reference

    def __init__(self, samples: SampleSet, schedule: Schedule, *, device: str = "auto",
                 seed: int = 0, precision: str | None = None) -> None:
        self.schedule = schedule
        self.device = resolve_device(device)
        if self.device.type == "cpu":
            keep_freed_memory()
        self.precision = resolve_precision(precision or schedule.training.precision, self.device)
        torch.manual_seed(seed)
        self.net = self.network_class(schedule.network).to(self.device)
        latent = self.net.latent
        decoder = [p for p in self.net.parameters() if p is not latent]
        groups = [{"params": decoder, "lr": schedule.training.lr, "base_lr": schedule.training.lr}]
        if latent is not None:
            groups.append({"params": [latent], "lr": LATENT_LR, "base_lr": LATENT_LR})
        self.optimizer = torch.optim.Adam(groups)
        # The sample set lives on the device once; each step gathers only its batch.
        self.points = torch.as_tensor(samples.points, device=self.device)
        self.sdf = torch.as_tensor(samples.sdf, device=self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        positive = self.sdf >= 0
        self.positive = torch.nonzero(positive).squeeze(1)
        self.negative = torch.nonzero(~positive).squeeze(1)
        self.active_layers = schedule.stages[0].layers
        self.done_steps = 0

    def _batch_indices(self) -> torch.Tensor:
        batch = self.schedule.training.batch
        if self.schedule.training.balance and len(self.positive) and len(self.negative):
            half = batch // 2
            pick_pos = torch.randint(len(self.positive), (batch - half,), device=self.device,
                                     generator=self.generator)
            pick_neg = torch.randint(len(self.negative), (half,), device=self.device,
                                     generator=self.generator)
            return torch.cat([self.positive[pick_pos], self.negative[pick_neg]])
        return torch.randint(len(self.sdf), (batch,), device=self.device,
                             generator=self.generator)

    def _decay(self) -> float:
        t = self.schedule.training
        return t.lr_decay ** (self.done_steps // t.lr_decay_every)

    def _code_penalty(self) -> torch.Tensor | float:
        latent = self.net.latent
        if latent is None:
            return 0.0
        ramp = min(1.0, self.done_steps / CODE_REG_RAMP_STEPS)
        return CODE_REG * ramp * latent.float().pow(2).mean()

    def run(self, cancel: Callable[[], bool] | None = None) -> Iterator[dict]:
        t = self.schedule.training
        stages = self.schedule.stages
        total = self.schedule.total_steps
        started = time.perf_counter()
        for k, stage in enumerate(stages, 1):
            yield {"event": "stage_started", "stage": k, "stages": len(stages),
                   "steps": stage.steps, "layers": stage.layers, "fade_in": stage.fade_in,
                   "epsilon": stage.epsilon, "lambda": stage.lam}
            self.active_layers = stage.layers
            self.net.train()
            # Losses stay on the device until the stage ends: no sync per step on a GPU.
            losses = torch.empty(stage.steps, device=self.device)
            stage_start = time.perf_counter()
            last_report = 0.0
            for step in range(stage.steps):
                # Also a Ctrl+C that a library swallowed (see errors.stop_signalled).
                if (cancel is not None and cancel()) or stop_signalled.is_set():
                    raise Cancelled
                # alpha reaches 1 on the stage's last step, so the stage ends with a plain layer.
                alpha = (step + 1) / stage.steps if stage.fade_in else 1.0
                for group in self.optimizer.param_groups:
                    group["lr"] = group["base_lr"] * self._decay()
                idx = self._batch_indices()
                with autocast(self.device, self.precision):
                    pred = self.net(self.points[idx], stage.layers, alpha)
                loss = curriculum_loss(pred, self.sdf[idx], epsilon=stage.epsilon, lam=stage.lam,
                                       delta=t.delta, hard=t.hard, semi_hard=t.semi_hard,
                                       easy=t.easy) + self._code_penalty()
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                latent = self.net.latent
                if latent is not None:
                    with torch.no_grad():
                        latent.mul_(CODE_BOUND / latent.norm().clamp(min=CODE_BOUND))
                losses[step] = loss.detach()
                self.done_steps += 1
                now = time.perf_counter()
                last = step == stage.steps - 1
                if last or step == 0 or now - last_report >= PROGRESS_INTERVAL_S:
                    last_report = now
                    elapsed = now - started
                    # Checked where the loss is read anyway: no extra sync on a GPU. Once
                    # NaN, the weights stay NaN, so a later check still catches it.
                    loss_now = float(losses[step])
                    if not math.isfinite(loss_now):
                        raise self._diverged(k, losses[:step + 1])
                    yield {"event": "progress", "stage": k, "step": step + 1,
                           "steps": stage.steps, "done_steps": self.done_steps,
                           "total_steps": total, "loss": loss_now,
                           "points_per_second": t.batch * (step + 1) / (now - stage_start),
                           "eta_seconds": elapsed / self.done_steps * (total - self.done_steps)}
            seconds = time.perf_counter() - stage_start
            history = losses.cpu()
            tail = history[-max(1, stage.steps // 10):]  # the stage's loss: its last tenth
            yield {"event": "stage_trained", "stage": k, "loss": float(tail.mean()),
                   "losses": history.tolist(), "train_seconds": seconds,
                   "points_per_second": t.batch * stage.steps / seconds}

    def _diverged(self, stage: int, losses: torch.Tensor) -> Diverged:
        """The failure of a stage whose ``losses`` (so far) end in one that is not finite."""
        bad = torch.nonzero(~torch.isfinite(losses.float())).squeeze(1)
        first = int(bad[0])
        return Diverged(
            f"training diverged: the loss became {float(losses[first])} at step {first + 1} "
            f"of stage {stage}, so the network's weights are lost; lower the learning rate "
            f"{learning_rate_note(self.schedule.training.lr)}")

    def field(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The current network as an SDF of points in the normalised frame."""
        return sdf_field(self.net, self.active_layers, self.device, self.precision)
