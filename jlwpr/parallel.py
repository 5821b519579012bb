"""A model's outputs learnt in parallel, one group of outputs per device (``docs/lwpr_notes.md``).

Each output's RF set learns independently, so the outputs can be split into groups:

- ``fit_parallel(state, X, Y, *, devices=None, chunk=1024)``: `jlwpr.fit` with the outputs split
  over devices (`jax.shard_map` over the group axis); the result is `fit`'s.
- ``groups_for(n_out, n_devices)``: how many groups that split makes.
- ``split_outputs(state, groups)`` / ``merge_outputs(stacked)``: a model as a stack of models
  of its output groups (a leading axis), and back.
"""

from jlwpr._src.parallel import fit_parallel, groups_for, merge_outputs, split_outputs

__all__ = ["fit_parallel", "groups_for", "merge_outputs", "split_outputs"]
