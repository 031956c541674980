"""Behind `tvsjax.allocator`: the allocation problem, the differentiable and exact solvers and
test problems (TVS_SPEC 7). Import the public names from `tvsjax.allocator`."""
