"""Session manager, state stores, worker pool and the pure per-frame compute function."""
