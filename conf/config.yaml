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
device: cpu               # or cuda, cuda:<index>
threads: 0                # torch intra-op threads; 0 = one per core
progress: true
logger: [csv, tensorboard]   # any of csv, tensorboard, wandb, mlflow
live: false               # serve the recordings' channels to the Foxglove app while training
live_port: 8765           # 0: any free port
live_max_clients: 8       # Foxglove clients at once (subprotocol foxglove.sdk.v1); slow ones are dropped
trainer:                  # the training budget; experiment presets change it
  iterations: 60
  num_envs: 8
  frames_per_batch: 800   # env frames per iteration (one frame = one step of one env, all agents)
  eval_every: 20          # iterations between periodic evaluations; 0: none
  eval_envs: 4
  eval_seed: 12345
  eval_steps: null        # null: the task's episode length
  checkpoint_every: 20    # iterations; 0: only at the end
  keep_checkpoints: 3
  record_eval: true       # recordings/eval_iter*.mcap of the periodic evaluations
  collector_workers: 1    # collectors, each stepping num_envs / workers envs; 1: in this process
  collector_backend: multiprocessing   # where workers run: multiprocessing (this machine) or ray
  ray_address: null       # collector_backend=ray: HOST:PORT of a cluster, or auto; null: a Ray started for the run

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
