# Slurm via submitit (hydra-submitit-launcher, `pip install scarlib[distributed]`): one Slurm job per run, submitted
# as a job array from the login node; Hydra waits for the results.
#   scarlib-train -m hydra/launcher=scarlib_submitit_slurm hydra.launcher.partition=cpu \
#       seed=0,1,2,3 experiment=flocking_ctde_dqn threads=4
# Match the torch threads to the CPUs Slurm grants: threads=<cpus_per_task>. The sweep directory must be on a file
# system that the compute nodes share (it holds .submitit/ and the runs).
defaults:
  - submitit_slurm
  - _self_

timeout_min: 120
cpus_per_task: 4
mem_gb: 8
tasks_per_node: 1
nodes: 1
partition: null          # your cluster's partition, e.g. hydra.launcher.partition=cpu
account: null
array_parallelism: 64    # at most this many runs of the sweep at once
