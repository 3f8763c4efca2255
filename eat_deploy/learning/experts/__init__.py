"""PPO experts: one rsl-rl policy per embodiment, gated on deterministic walking tests.

Shaped like rsl-rl's own split, each module named after what it holds:

* :mod:`.settings`: the PPO settings, the step caps and the rsl-rl train config built from them;
* :mod:`.vec_env`: rsl-rl's ``VecEnv`` over :class:`sim_twin.env.LeggedEnv`;
* :mod:`.runner`: one expert (``train_one``): rsl-rl's ``OnPolicyRunner`` trains, the gate stops it;
* :mod:`.grid`: every shape of a grid (``train_grid``): the root race, warm starts from the nearest
  passing parent, local process or Ray pools;
* :mod:`.registry`: shape names, ``manifest.json``, export of trained actors;
* :mod:`.gate`: the deterministic gates (``evaluate`` for task v1, ``evaluate_v2`` and its ``GATE_V2`` table for
  task v2), ``check_experts``, the quality scores;
* :mod:`.gait`: the gait recorder (swing apexes, stance fractions) and the gait diagram.

Only :mod:`.vec_env`, :mod:`.runner` and :mod:`.grid` need torch and rsl-rl; the registry and the
gate run on the base install (the experts are NumPy policies).
"""
