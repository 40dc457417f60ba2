# Collection overlaps the updates: num_workers processes (TorchRL's MultiAsyncCollector) each
# step a contiguous share of the tasks while the main process updates; every round, one batch of
# each worker is put back together into the [T, steps] batch the serial collector yields.
# Raise algo.env_steps_per_batch (e.g. to 10-50) so that a round is worth the inter-process hop.
# Resume continues the run but restarts the workers' envs at fresh episodes (not bit-exact).
kind: async
# Worker processes, 1 <= num_workers <= number of tasks (MT50 over 3: 17, 17 and 16 tasks).
num_workers: 2
# The workers act with their own copy of the actor's weights, refreshed after the update round
# in which this many updates were made since the last refresh (1: after every update round).
weight_sync_every: 1
