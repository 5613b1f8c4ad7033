"""The MuJoCo environments (paper section 6.1, appendix K), on MJX or MuJoCo's C engine.

``walker2d_wind`` / ``walker2d_wind_pomdp`` (``walker2d_wind.py``), ``halfcheetah_tiles``
(``halfcheetah_tiles.py``) and ``arm7dof_tracking`` (``arm7dof_tracking.py``) share these
conventions:

- models compile once, on the host, when the environment is built; ``reset`` and ``step`` are
  jit- and vmap-able with static shapes, around one of two physics backends
  (``envs.make(name, physics=...)``, ``physics.py``): ``"mjx"``, pure JAX
  (``mujoco.mjx``), for accelerators, or ``"c"``, MuJoCo's C engine through a batched host
  callback (``c_physics.py``), for CPUs; ``"auto"`` picks by JAX's default backend;
- a decision holds the action for ``frame_skip`` physics steps (a static parameter);
- actions lie in [-1, 1] per actuator;
- episodes last ``episode_length = 1000`` decisions at most; after ``done`` a step changes
  nothing and returns reward 0 (``physics.freeze_after_done``).

Importing any of these environments (``envs.mjx.physics``) adds
``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` (unless that flag is set there
already, or the jaxlib is not 0.10, whose XLA has it): see
``physics.prefer_legacy_cpu_fusion``. This package itself imports nothing, so
``envs.registered()`` and the non-MJX environments leave XLA's flags alone.
"""
