# Local parallel sweeps on one machine (hydra-joblib-launcher, `pip install scarlib[distributed]`):
#   scarlib-train -m hydra/launcher=scarlib_joblib seed=0,1,2,3 experiment=tiny threads=1
# Each job trains with `threads` torch threads: keep n_jobs × threads ≤ the machine's cores
# (2 jobs × threads=1 on 2 cores). Override the pool size with hydra.launcher.n_jobs=N.
defaults:
  - joblib
  - _self_

n_jobs: 2
prefer: processes
