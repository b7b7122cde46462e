# Run and multirun folders are named by ${bev360.run_id:} (registered by bev360.config), one id for every process
# of a job: $BEV360_RUN_ID if set; slurm-<job id> (slurm-<array job>_<task> in an array) in a SLURM job, so a
# requeued job finds its folder again; torchrun-<--rdzv-id> under torchrun; otherwise the start time to the
# microsecond, then the pid, e.g. 2026-12-15_06-45-12_123456-p4242: names sort by start time, and two runs started
# at once never share a folder (checkpoints, metrics.json). docs/cluster.md.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${bev360.run_id:}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${bev360.run_id:}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  handlers:
    file:
      # one log per run, named after the task
      filename: ${hydra.runtime.output_dir}/${task_name}.log
