"""The paper's experiments: the Puma 560 tracking the asterisk under CT and LWPR control.

Modules, one concern each: `sweeps.trajectory` (asterisk task, IK), `sweeps.control` (gains,
feed-forward + PD), `sweeps.closed_loop` (the jitted 400 Hz loop), `sweeps.protocol` (stages,
RMS per cycle), `sweeps.settings` (overridable numbers), `sweeps.report` (tables, figures) and
`sweeps.paper` (the command line ``python -m sweeps.paper``).
"""
