"""Training: the loop (splits in memory, fit, devices), the forward and inverse trainers, and the
distractor augmentation."""
