"""Records and signals, metrics of recordings, reports, plots, sweeps."""
