"""MuJoCo environments simulated with MJX (paper section 6.1, appendix K).

``walker2d_wind`` / ``walker2d_wind_pomdp`` (``walker2d_wind.py``), ``halfcheetah_tiles``
(``halfcheetah_tiles.py``) and ``arm7dof_tracking`` (``arm7dof_tracking.py``) share these
conventions:

- models compile once, on the host, when the environment is built; ``reset`` and ``step`` are
  pure JAX around ``mujoco.mjx`` (the JAX backend), jit- and vmap-able, with static shapes;
- a decision holds the action for ``frame_skip`` physics steps (a static parameter);
- actions lie in [-1, 1] per actuator;
- episodes last ``episode_length = 1000`` decisions at most; after ``done`` a step changes
  nothing and returns reward 0 (``physics.freeze_after_done``).

Importing any of these environments (``envs.mjx.physics``) adds
``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` (unless that flag is set there
already): see ``physics.prefer_legacy_cpu_fusion``. This package itself imports nothing, so
``envs.registered()`` and the non-MJX environments leave XLA's flags alone.
"""
