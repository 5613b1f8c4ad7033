"""The MuJoCo environments (paper section 6.1, appendix K), on MJX or MuJoCo's C engine.

``walker2d_wind`` / ``walker2d_wind_pomdp``, ``halfcheetah_tiles`` and ``arm7dof_tracking``
share one set of conventions (host-compiled models, ``frame_skip``, actions in [-1, 1], 1000
decisions at most, nothing changes after ``done``) and a choice of physics backend
(``physics="c" | "mjx" | "auto"``). This package imports nothing; importing an environment
sets an XLA CPU flag (``physics.prefer_legacy_cpu_fusion``). All of it: docs/ENVS.md.
"""
