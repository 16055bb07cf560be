"""Baselines trained in PlanningEnv (stable-baselines3): ``coworld-rl baseline sb3``."""
