"""How a run executes, below every stage: where its jobs run (`executor`: the `Executor` protocol and
what every worker does first; `local`: fresh processes on this machine; `ray_cluster`: one Ray task per
job), where its artifacts live (`store`: content-keyed, atomic, checked by digest), what it logs
(`logs`: the run log, stage timings, progress, training curves), and how a user's own code is called
(`usercode`: calls under a time limit, the user's frame named on failure). It imports nothing of the
runtime above `runtime.errors`."""
