"""A one-line progress bar on stderr for people at a terminal (not used with --events)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

# Where the stream is no terminal (a log file, a farm's collector), the bar is a line of
# progress this often instead: a log silent for the minutes a stage can take on a CPU trips
# "no output" watchdogs, and tells nobody how far it got.
LOG_EVERY_SECONDS = 60.0


def format_seconds(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    minutes, seconds = divmod(seconds, 60)
    return f"{minutes}m{seconds:02d}s" if minutes else f"{seconds}s"


class ProgressBar:
    def __init__(self, stream: TextIO | None = None, width: int = 24) -> None:
        # sys.stderr as it is now (a default argument would keep the one at import, which a
        # host that swaps it, a test's capture, may have closed since).
        self.stream, self.width = stream or sys.stderr, width
        self.live = self.stream.isatty()
        self._open = False
        self._said = time.monotonic()  # when the last line was written

    def _line(self, text: str) -> None:
        if self._open:
            self.stream.write("\r\033[K" if self.live else "\n")
        self.stream.write(text + "\n")
        self._open = False
        self.stream.flush()
        self._said = time.monotonic()

    def show(self, event: dict) -> None:
        kind = event["event"]
        if kind == "warning":
            self._line(f"warning: {event['message']}")
        elif kind == "sampled":
            self._line(f"sampled {event['samples']:,} points in {event['seconds']:.1f}s")
        elif kind == "progress":
            where = (f"stage {event['stage']} step {event['step']}/{event['steps']} "
                     f"loss {event['loss']:.5f} {format_seconds(event['eta_seconds'])} left")
            if self.live:
                done = event["done_steps"] / max(1, event["total_steps"])
                filled = int(done * self.width)
                bar = "#" * filled + "-" * (self.width - filled)
                self.stream.write(f"\r[{bar}] {where}\033[K")
                self.stream.flush()
                self._open = True
            elif time.monotonic() - self._said >= LOG_EVERY_SECONDS:
                self._line(f"progress: {where}")  # not "stage …", a stage's own line
        elif kind == "stage_finished":
            at = f"at {event['resolution']}^3"
            quality = (f"no surface {at}" if event["chamfer_x1e3"] is None
                       else f"chamfer x1e3 {event['chamfer_x1e3']:.4f} {at}")
            layers = f"{event['layers']} layers" + (" (last fading in)" if event["fade_in"] else "")
            self._line(f"stage {event['stage']}/{event['stages']}: {event['steps']:,} steps, "
                       f"{layers}, "
                       f"eps {event['epsilon']:g}, lambda {event['lambda']:g}, "
                       f"loss {event['loss']:.5f}, {quality} "
                       f"({event['train_seconds']:.1f}s train, "
                       f"{event['points_per_second']:,.0f} points/s)")
        elif kind == "finished":
            # The result is meshed at the final resolution, finer than the stages', so its
            # Chamfer is not the last stage's; without this line it shows only in report.json.
            final = event["final"]
            label = f"final mesh at {final['resolution']}^3"
            if final["chamfer_x1e3"] is None:
                self._line(f"{label}: no surface")
            else:
                self._line(f"{label}: {final['faces']:,} faces, "
                           f"chamfer x1e3 {final['chamfer_x1e3']:.4f}, "
                           f"mesh accuracy {final['mesh_accuracy']:.5f}, emd {final['emd']:.5f}")
            # Not "done" without the final mesh: the command line explains it after this.
            outcome = "trained, with no final mesh," if event["no_surface"] else "done"
            self._line(f"{outcome} in {format_seconds(event['total_seconds'])}: "
                       f"{event['out_dir']}")
