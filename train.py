"""Train a policy from the shell: ``python train.py --env load_balance --baseline meta``.

Every field of ``idb_jax.TrainConfig`` is a flag, plus the run options below: ``--help`` lists
them in groups, one line each with its choices and default, and ``-H`` (``--help-verbose``)
adds their descriptions (the fields' docstrings). An error in a flag, a config or a run
folder is one line, ``train.py: error: ...``, with exit code 2, before any work. Each run
writes a run folder (config, metrics as JSONL and CSV, evaluations, checkpoints, plots; see
``idb_jax.runs``) and prints where it is; at the end it prints the test reward of the learned
policy next to the heuristics' on the same unseen inputs.
The learning curve (``RUN/plots/learning_curve.png``) is drawn after each run;
``python -m idb_jax.plot RUN`` draws it and the other figures again at any time.
The command is ``idb_jax.cli`` (the flags, --help, the errors) and ``idb_jax.command`` (main).

    python train.py --env load_balance_2 --baseline group --num-seeds 3
    python train.py --save-config my.json --baseline meta      # write a config, run nothing
    python train.py --config my.json --seed 7                  # run it, overriding a field
    python train.py --resume runs/load_balance-a2c-meta-...    # continue a stopped run
    python train.py --baseline meta --compare state            # two baselines: table, figure
    python train.py --preset abr --num-seeds 3                 # an env's tuned settings
"""

from __future__ import annotations

import sys

# the command's names that tests and benchmarks import from train.py
from idb_jax.cli import RunOptions, help_texts, parse, parse_sweep
from idb_jax.command import main, report

__all__ = ["RunOptions", "help_texts", "main", "parse", "parse_sweep", "report"]

if __name__ == "__main__":
    sys.exit(main())
