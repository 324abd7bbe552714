# Submitit's local executor (hydra-submitit-launcher, `pip install scarlib[distributed]`): each job is a separate
# process on this machine, submitted and awaited the way a Slurm job would be; a dry run of scarlib_submitit_slurm.
#   scarlib-train -m hydra/launcher=scarlib_submitit_local seed=0,1 experiment=tiny threads=1
# All jobs of a sweep start at once: keep (jobs × threads) ≤ the machine's cores. Logs of each job are under
# <sweep dir>/.submitit/<job id>/.
defaults:
  - submitit_local
  - _self_

timeout_min: 60
cpus_per_task: 1
tasks_per_node: 1
nodes: 1
