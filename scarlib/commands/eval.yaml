# scarlib-eval: a Hydra app over scarlib.evaluate.run.evaluate_run (nothing is written but eval/ and
# recordings/eval_n*.mcap in the run directory).
defaults:
  - schema_eval
  - command
  - _self_

hydra:
  job:
    name: scarlib-eval
  help:
    app_name: scarlib-eval
    header: |
      scarlib-eval run_dir=PATH [key=value ...]: evaluate a trained run's greedy policy at several swarm sizes
      over many seeds, beside the task's baselines (random, stand_still, heuristic). run_dir may also be a sweep
      directory: each run under it is evaluated. Writes <run>/eval/eval.json, per-N plots and recordings.
    footer: |
      Options (schema scarlib.config.schema.EvalConfig):
        run_dir     a run directory (holding checkpoints/last.pt) or a sweep directory of runs   (required)
        n_agents    N or [N,...]; null: [50,100,200] for a shared (ctde) policy, the run's own N for dtde
        seeds       layouts per N (>= 1)          steps     steps per episode (>= 1)
        baselines   random, stand_still and the task's heuristic beside the policy (true/false)
        record      recordings/eval_n<N>.mcap (true/false)    render   per-N GIF and first/last frames
        env_seed    seed of the layouts' generator (>= 0)     device   cpu, cuda, cuda:<index>
        live        serve the recordings' channels to the Foxglove app while evaluating; live_port (0: any), live_max_clients
      Example: scarlib-eval run_dir=outputs/runs/RUN n_agents=[50,100,200] seeds=16 steps=100
      --cfg job prints the resolved options; Hydra's own flags: --hydra-help.
