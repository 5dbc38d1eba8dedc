"""Training: LeRobot / LIBERO dataset readers, in-context sampler, normalization stats, trainer."""
