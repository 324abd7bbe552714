# An existing Ray cluster (hydra-ray-launcher, `pip install scarlib[distributed]`): the sweep's driver connects to
# the cluster's GCS address and runs one Ray task per job on its nodes.
#   ray start --head --port=6379 --num-cpus=4            # on the head node (once)
#   scarlib-train -m hydra/launcher=scarlib_ray_cluster hydra.launcher.ray.init.address=HEAD:6379 \
#       seed=0,1,2,3 experiment=flocking_ctde_dqn threads=2 hydra.launcher.ray.remote.num_cpus=2
# Every node needs the same scarlib environment, and the sweep directory (hydra.sweep.dir) must be on a file
# system that all nodes share, since each job writes its run directory where it runs. With Ray's token
# authentication (the default), export the cluster's token (RAY_AUTH_TOKEN / RAY_AUTH_TOKEN_PATH) for the driver.
# On one machine, bind Ray to loopback only: RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 for `ray start` and the driver,
# and address 127.0.0.1:PORT.
defaults:
  - ray
  - _self_

ray:
  init:
    address: ???              # the cluster's GCS address, HOST:PORT (`ray start --head` prints it)
    # hydra-ray-launcher 1.2.2 otherwise adds object_store_memory=75MB, which ray.init refuses when connecting
    # to an existing cluster ("object_store_memory must not be provided"): an explicit null keeps it out.
    object_store_memory: null
  remote:
    num_cpus: 1               # CPUs reserved per job; match threads=<num_cpus>
