"""The old name of ``idb_jax.figures`` (the figure functions): ``import idb_jax.plots`` gives
that module itself. ``idb_jax.plot`` is the command line that draws them from run folders."""

import sys

from idb_jax import figures

sys.modules[__name__] = figures
