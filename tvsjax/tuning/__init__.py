"""The tuner behind `tvsjax.tune`, one file per step of a job (issue 9, issue 10):

- `spec`: the job file (TOML) parsed and validated; defaults; groups of tuned parameters;
- `objective`: the per-scenario objective against FIXED targets, and the robust aggregate;
- `step`: the loss, its gradient and the optax update as one compiled step (one program, or a
  forward and a backward program compiled in parallel);
- `checkpoint`: the run directory's checkpoint (equinox leaves + append-only history);
- `validate`: evaluation of whole scenario sets, exact-allocator validation, tables;
- `report`: figures and the knot/term summaries;
- `loop`: the optimisation loop with held-out evaluation and early stopping (`run`).
"""
