"""Printing a job in one process: the controllers, the layer loop, calibration runs, the
result directory, its figures and the paper's tables."""
