# bev360's SLURM preset: hydra-submitit-launcher's `submitit_slurm` (which this file extends and leaves as it is)
# with the settings a bev360 training job needs. Each grid point or Optuna trial becomes one SLURM job:
#   python -m bev360.train -m hydra/launcher=slurm trainer=slurm trainer.devices=4 trainer.num_nodes=2 \
#       hydra.launcher.partition=gpu model.loss.gamma=0,1,2
# Run it on a login node; the jobs run the same Python (sys.executable) on a shared filesystem. docs/cluster.md.
defaults:
  - submitit_slurm

# one job's time limit (minutes); a longer training goes on in the requeued job
timeout_min: 1440
# one task per GPU on each node, as Lightning's SLURMEnvironment (trainer=slurm) expects
nodes: ${trainer.num_nodes}
tasks_per_node: ${trainer.devices}
gpus_per_node: ${trainer.devices}
# data loader workers plus the training process itself (null: the partition's default)
cpus_per_task: null
mem_gb: null
name: bev360-${task_name}
# SLURM sends SIGUSR1 90 s before the time limit: the requeue_signal of trainer=slurm, so Lightning writes
# <run dir>/hpc_ckpt_<n>.ckpt and requeues the job, which resumes from it in the same run dir. This key replaces
# the plugin's own --signal=USR2@<signal_delay_s> (submitit's requeue, which would restart training from scratch).
# --requeue: the job may be requeued (`scontrol requeue` refuses a job that may not).
additional_parameters:
  signal: SIGUSR1@90
  requeue: true
# submitit's own resubmission on timeout stays off: Lightning requeues
max_num_timeout: 0
# shell lines run in the sbatch script before srun (module loads, exports); a list replaces this one
setup:
  # a hung or crashed job prints every thread's Python traceback to its log
  - export PYTHONFAULTHANDLER=1
