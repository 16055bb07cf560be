"""PNG figures (matplotlib, Agg backend): training curves, bird's-eye views, metric bars.

``coworld-rl plot RUN_DIR`` (:mod:`coworld_rl.plots.run`) regenerates every figure of a run folder.
"""
