"""stable-baselines3's PPO: the command line and training loop (:mod:`~.train`), the checks run
before anything is written (:mod:`~.checks`), the export of a model as run-folder data
(:mod:`~.export`), the MAPPO policy (:mod:`~.mappo`) and the residual mode's wrappers
(:mod:`~.residual`)."""
