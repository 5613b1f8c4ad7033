"""Run by path (``python benchmarks/NAME.py``), a script has this folder on ``sys.path``, not
the repository; importing this module puts the repository root first, so that ``idb_jax``,
``envs`` and ``benchmarks`` import from this checkout, as they do under ``python -m
benchmarks.NAME``. Each script starts with

    if not __package__:  # run by path: the repository root on sys.path
        import _bootstrap  # noqa: F401
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
