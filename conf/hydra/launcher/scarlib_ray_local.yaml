# Ray on this machine (hydra-ray-launcher, `pip install scarlib[distributed]`): the launcher starts a private
# single-node Ray with ray.init() and runs one Ray task per job, each holding `ray.remote.num_cpus` CPUs.
#   RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 RAY_USAGE_STATS_ENABLED=0 \
#   scarlib-train -m hydra/launcher=scarlib_ray_local seed=0,1,2,3 experiment=tiny threads=1
# RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps every Ray service on 127.0.0.1 (otherwise Ray binds to the host's
# routable address); RAY_USAGE_STATS_ENABLED=0 stops Ray's usage report. Keep threads == ray.remote.num_cpus.
defaults:
  - ray
  - _self_

ray:
  init:
    address: null             # start a local Ray instance for this sweep
    num_cpus: null            # CPUs Ray may use (null: all cores)
    include_dashboard: false
  remote:
    num_cpus: 1               # CPUs reserved per job: at most num_cpus / remote.num_cpus jobs at once
