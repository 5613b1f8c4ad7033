"""Live progress of a run, as a ``progress_fn`` for ``train``.

On a terminal: a tqdm bar over iterations that starts with the latest train return and test
reward (visible at 80 columns), then the iteration count, the bar, tqdm's time left and env
steps per second. Elsewhere (CI logs, files, notebooks' captured output): one plain line per
evaluation, so logs stay readable. It runs between compiled chunks of ``eval_every``
iterations, never inside them. A ``warning`` in the info (``train`` gives one while the policy
has stalled) comes first on the bar and after the numbers on a line.

Before the first iteration, ``train`` compiles and runs several programs (the initial state,
the heuristics' and the untrained policy's tests, then the training step) and announces each
through ``Progress.starting``, so a long wait says what it waits for; the first line then says
how long each took. Steps per second leave all of that out: ``train`` gives
``steps_per_second`` over each chunk's own run.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm import tqdm

# The bar: the returns first, then the count, the rate and the time left, and the bar itself
# in what width is left; a narrow terminal cuts the end of the line, not the returns. The time
# left is ours, from the chunks' own runs (tqdm's rate would count the compile).
BAR_FORMAT = "{desc}{n_fmt}/{total_fmt}{postfix} |{bar}|"


def returns_text(info: dict[str, Any]) -> str:
    """``train -1.234e+05  test -1.234e+05``: the latest train return and test reward."""
    return f"train {info['train_return']:.4g}  test {info['test_return']:.4g}"


def setup_text(info: dict[str, Any]) -> str | None:
    """The first call's account of the wait before the first iteration, or None."""
    compiled = info.get("compile_seconds")
    if compiled is None:
        return None
    text = f"compiled the training step in {compiled:.1f} s"
    phases = info.get("setup_seconds") or {}
    if phases:
        parts = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in phases.items())
        text += f", after {sum(phases.values()):.1f} s of set-up ({parts})"
    return text + "; steps/s leaves both out" if phases else text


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
            self.bar = tqdm(
                total=total, unit="it", file=self.stream, dynamic_ncols=True,
                bar_format=BAR_FORMAT,
            )  # fmt: skip
        self.done = 0
        self.last = (0.0, 0.0)  # (env_steps, seconds) at the previous call
        if self.bar is not None:
            self.bar.set_description_str("starting ", refresh=True)

    def starting(self, what: str) -> None:
        """``train`` announces what it compiles or runs before the first iteration."""
        if self.bar is not None:
            self.bar.set_description_str(f"{what} ", refresh=True)
        elif self.mode == "lines":
            print(f"{what}...", file=self.stream, flush=True)

    def __call__(self, iteration: int, info: dict[str, Any]) -> None:
        steps, seconds = info["env_steps"], info.get("seconds", 0.0)
        # ``train`` measures each chunk's own run (no compile, no set-up); another caller's
        # info gets the rate since the previous call.
        rate = info.get("steps_per_second")
        if rate is None:
            rate = (steps - self.last[0]) / max(seconds - self.last[1], 1e-9)
        chunk_seconds = (steps - self.last[0]) / max(rate, 1e-9)
        left = (self.total - iteration) * chunk_seconds / max(iteration - self.done, 1)
        self.last = (steps, seconds)
        warning = info.get("warning")
        setup = setup_text(info)
        if self.bar is not None:
            if setup is not None:
                self.bar.write(setup, file=self.stream)
            self.bar.update(iteration - self.done)
            head = f"WARNING: {warning.split(':')[0]} | " if warning else ""
            self.bar.set_description_str(f"{head}{returns_text(info)} | ", refresh=False)
            self.bar.set_postfix_str(
                f"{rate:.3g} steps/s, {tqdm.format_interval(left)} left", refresh=True
            )
        elif self.mode == "lines":
            if setup is not None:
                print(setup, file=self.stream)
            width = len(str(self.total))
            print(
                f"iteration {iteration:>{width}}/{self.total}  {returns_text(info)}  "
                f"{rate:.3g} steps/s  {seconds:.0f} s"
                + (f"  WARNING: {warning}" if warning else ""),
                file=self.stream,
                flush=True,
            )
        self.done = iteration

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
