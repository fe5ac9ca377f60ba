"""The trainers, each a thin adapter from a training library to the run-folder format of
:mod:`training.runs`:

- :mod:`training.trainers.sb3`: stable-baselines3 PPO in the modes ``single``, ``multi``,
  ``residual`` and ``mappo`` (``python -m training.train_ppo``);
- :mod:`training.trainers.rllib`: Ray RLlib PPO, single- and multi-agent
  (``python -m training.train_rllib``);
- :mod:`training.trainers.benchmarl`: BenchMARL's MAPPO, IPPO and MASAC
  (``python -m training.train_benchmarl``).

What they share is in :mod:`training.trainers.common` (the seed range, the env config from
the command line, ``TrainingDiverged``) and :mod:`training.runs` (the record with its row label, the data-only
export, ``--overwrite``, the evaluation history, stop signals). A new trainer is its adapter
here, its config in ``training/configs`` and its tests: evaluation and comparison read its runs
through the record and the exported arrays, and never name it.
"""
