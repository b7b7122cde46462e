# Project root: $PROJECT_ROOT, else the directory the command runs in (Hydra does not chdir).
root_dir: ${oc.env:PROJECT_ROOT,${hydra:runtime.cwd}}
data_dir: ${paths.root_dir}/data
log_dir: ${paths.root_dir}/logs
# the run directory Hydra creates: metrics.json, checkpoints/, csv/, wandb/, bev/
output_dir: ${hydra:runtime.output_dir}
work_dir: ${hydra:runtime.cwd}
