"""The product's commands and their helpers: track, export (with its calibration), align, predict,
eval forward; figures and video writing."""
