"""The paper's experiments: the Puma 560 tracking the asterisk under CT and LWPR control.

Modules, one concern each: `sweeps.trajectory` (asterisk task, IK), `sweeps.control` (gains,
feed-forward + PD), `sweeps.closed_loop` (the jitted 400 Hz loop), `sweeps.protocol` (stages,
RMS per cycle), `sweeps.settings` (overridable numbers), `sweeps.experiment` (the fixed parts
built from them), `sweeps.report` (tables, figures), `sweeps.sweep` (hyperparameter sweeps:
search space, task, sharded execution, scoring, resumable results) and the command lines
``python -m sweeps.paper``, ``python -m sweeps.grid`` and ``python -m sweeps.calibrate``, which
share one vocabulary (`sweeps.cli`: ``--protocol``, ``--controllers``).
"""
