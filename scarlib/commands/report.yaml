# scarlib-report: a Hydra app over scarlib.report.write.build_report.
defaults:
  - schema_report
  - command
  - _self_

hydra:
  job:
    name: scarlib-report
  help:
    app_name: scarlib-report
    header: |
      scarlib-report path=PATH [out=PATH]: a report over one run or a sweep: report.md (figures in
      report_figures/), report.json and marl_eval.json (marl-eval's raw-data layout). Across seeds: mean ± std,
      95% t-interval and, with rliable, IQM with stratified-bootstrap CIs, probability of improvement and
      performance profiles. Failed and unfinished runs are listed apart.
    footer: |
      Options (schema scarlib.config.schema.ReportConfig):
        path   a run directory, a Hydra multirun directory, or a directory of runs   (required)
        out    where to write the report (default: path)
      Example: scarlib-report path=outputs/multirun/2026-12-14/10-00-00
      --cfg job prints the resolved options; Hydra's own flags: --hydra-help.
