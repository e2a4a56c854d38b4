"""calibration: everything that meets data (dataset loading, regressors, identification)."""
