"""Session manager, state stores, worker pool and the per-frame compute the workers run."""
