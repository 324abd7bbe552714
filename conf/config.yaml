# The default experiment: flocking (cohesion & collision), one shared DQN policy (CTDE).
defaults:
  - base_config
  - task: flocking
  - observation: ${task}
  - algorithm: dqn
  - mode: ctde
  - model: mlp
  - _self_
  - experiment: default

seed: 0
device: cpu

hydra:
  callbacks:
    run_directory:  # validates, guards and (on failure) cleans the run directory before/after Hydra writes it
      _target_: scarlib.cli.RunDirectoryGuard
  job_logging:
    handlers:
      file:
        delay: true  # the log file appears with its first line, not before (a refused command writes nothing)
  help:
    app_name: scarlib-train
  job:
    name: scarlib-train
    chdir: false
  run:
    dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}_${task.name}_${algorithm.name}_${mode.name}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}_${task.name}_${algorithm.name}_${mode.name}_seed${seed}
