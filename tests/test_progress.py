"""The progress a run prints (``idb_jax.progress``): what a newcomer reads while it trains."""

import fcntl
import os
import pty
import re
import select
import struct
import termios

from idb_jax.progress import Progress

INFO = {"env_steps": 3.8e6, "seconds": 90.0, "train_return": -123456.7,
        "test_return": -98765.4, "steps_per_second": 3.81e5}  # fmt: skip


def render_on_a_terminal(columns: int, calls) -> list[str]:
    """The frames that ``Progress`` draws on a pseudo-terminal ``columns`` wide (mode auto, so
    a bar, as in a shell), ANSI codes removed."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    stream = os.fdopen(slave, "w")
    progress = Progress(2000, "auto", stream)
    for iteration, info in calls:
        progress(iteration, info)
    stream.flush()
    out = b""
    while select.select([master], [], [], 0.5)[0]:
        out += os.read(master, 65536)
    stream.close()
    os.close(master)
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", out.decode())
    return [frame for frame in re.split(r"[\r\n]", text) if frame.strip()]


def test_progress_bar_at_80_columns():
    """At 80 columns the bar ended at ``steps/s=3.81e+05, tr``: the returns came last and were
    cut. They come first now, then the count, the rate and the time left."""
    warned = {**INFO, "env_steps": 7.6e6, "warning": "policy collapsed (entropy 0): ..."}
    frames = render_on_a_terminal(80, [(100, INFO), (200, warned)])
    assert all(len(frame) < 80 for frame in frames)  # tqdm cuts a line at the width
    first, second = frames[-2:]
    assert first.startswith("train -1.235e+05  test -9.877e+04 | 100/2000, 3.81e+05 steps/s, ")
    assert "03:09 left" in first  # 1,900 iterations at 10 s per 100 (the rate's), no compile
    assert second.startswith("WARNING: policy collapsed (entropy 0) | train -1.235e+05  test "
                             "-9.877e+04")  # fmt: skip


def test_progress_lines_fit_80_columns():
    """Outside a terminal: one line per evaluation, returns first, within 80 columns."""
    import io

    stream = io.StringIO()
    progress = Progress(2000, "lines", stream)
    progress(100, INFO)
    (line,) = stream.getvalue().splitlines()
    assert line == "iteration  100/2000  train -1.235e+05  test -9.877e+04  3.81e+05 steps/s  90 s"
    assert len(line) <= 80
