"""User workflows: reward sweeps (sweep.py) and the paper ablations (ablate.py), with seed statistics (stats.py)."""
