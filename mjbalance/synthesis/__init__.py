"""Making push-table entries: optimized gains, sweeps over push sizes, late entries."""
