"""Live progress of a run, as a ``progress_fn`` for ``train``.

On a terminal: a tqdm bar over iterations with env steps per second, the latest train
return and test reward, and tqdm's time left. Elsewhere (CI logs, files, notebooks' captured
output): one plain line per evaluation, so logs stay readable. It runs between compiled
chunks of ``eval_every`` iterations, never inside them. A ``warning`` in the info (``train``
gives one while the policy has stalled) is printed after the numbers.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm import tqdm


class Progress:
    def __init__(self, total: int, mode: str = "auto", stream: TextIO | None = None):
        """``mode``: "bar", "lines", "none", or "auto" (a bar on a terminal, else lines)."""
        if mode not in ("auto", "bar", "lines", "none"):
            raise ValueError(f"progress mode must be auto, bar, lines or none, got {mode!r}")
        self.stream = stream or sys.stderr
        if mode == "auto":
            mode = "bar" if getattr(self.stream, "isatty", lambda: False)() else "lines"
        self.mode, self.total = mode, total
        self.bar = None
        if mode == "bar":
            self.bar = tqdm(total=total, unit="it", file=self.stream, dynamic_ncols=True)
        self.done = 0
        self.last = (0.0, 0.0)  # (env_steps, seconds) at the previous call
        # The first chunk waits for the compiler (tens of seconds): say so, not a silent wait.
        if self.bar is not None:
            self.bar.set_description("compiling the training step")
        elif mode == "lines":
            print("compiling the training step (the first chunk waits for it)...", file=self.stream,
                  flush=True)  # fmt: skip

    def __call__(self, iteration: int, info: dict[str, Any]) -> None:
        # The rate over the latest chunk (the first one also pays for compilation).
        steps, seconds = info["env_steps"], info.get("seconds", 0.0)
        rate = (steps - self.last[0]) / max(seconds - self.last[1], 1e-9)
        self.last = (steps, seconds)
        warning = info.get("warning")
        compiled = info.get("compile_seconds")
        if self.bar is not None:
            if compiled is not None:
                self.bar.set_description(f"compiled in {compiled:.0f} s")
            self.bar.update(iteration - self.done)
            postfix = {
                "steps/s": f"{rate:.3g}",
                "train": f"{info['train_return']:.4g}",
                "test": f"{info['test_return']:.4g}",
            }
            if warning:
                postfix["WARNING"] = warning.split(":")[0]
            self.bar.set_postfix(postfix, refresh=True)
        elif self.mode == "lines":
            if compiled is not None:
                print(f"compiled the training step in {compiled:.1f} s", file=self.stream)
            print(
                f"iteration {iteration:6d}/{self.total}  train return "
                f"{info['train_return']:12.5g}  test return {info['test_return']:12.5g}  "
                f"{rate:10.0f} env steps/s  {info.get('seconds', 0.0):7.0f} s"
                + (f"  WARNING: {warning}" if warning else ""),
                file=self.stream,
                flush=True,
            )
        self.done = iteration

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
