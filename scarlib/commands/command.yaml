# What scarlib-eval, scarlib-report and scarlib-bench share: Hydra apps that write nothing of Hydra's own (no
# output directory, no .hydra/, no log file), print plain lines, and show their options in --help.
defaults:
  - override /hydra/job_logging: none
  - override /hydra/hydra_logging: none

hydra:
  output_subdir: null
  run:
    dir: .
  job:
    chdir: false
  help:
    template: |
      ${hydra.help.header}
      ${hydra.help.footer}
