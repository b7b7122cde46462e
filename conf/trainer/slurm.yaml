# Multi-node DDP under SLURM, one task per GPU, resumed after a requeue (recipe: docs/cluster.md):
#   srun python -m bev360.train experiment=quickstart trainer=slurm     (in an sbatch file with --signal=SIGUSR1@90)
# Lightning's SLURMEnvironment reads ranks and the main node from SLURM's variables (MASTER_ADDR / MASTER_PORT
# win if exported). When SLURM sends requeue_signal before the time limit, Lightning writes
# <run dir>/hpc_ckpt_<n>.ckpt, calls `scontrol requeue $SLURM_JOB_ID` and stops; the requeued job has the same
# run dir (${bev360.run_id:} is slurm-<job id>) and Lightning resumes from the newest hpc_ckpt_<n>.ckpt there.
# The sbatch --signal must name the same signal as requeue_signal.
defaults:
  - ddp

# Tasks per node and nodes of the allocation (sbatch --ntasks-per-node / --nodes); Lightning refuses a mismatch.
# Outside an allocation (composing on a login node, submitit's parent process) 1 and 1: set them there.
devices: ${oc.decode:${oc.env:SLURM_NTASKS_PER_NODE,1}}
num_nodes: ${oc.decode:${oc.env:SLURM_NNODES,1}}
# the plugin list of ddp.yaml, with the SLURM cluster environment added (a list replaces, it does not merge)
plugins:
  - _target_: bev360.models.sync_batchnorm.TimmSyncBatchNorm
    enabled: ${trainer.sync_batchnorm}
  - _target_: lightning.pytorch.plugins.environments.SLURMEnvironment
    # false: no handler, no hpc checkpoint; the job ends at its time limit
    auto_requeue: true
    # the member of signal.Signals with this name (sbatch --signal=SIGUSR1@90 sends SIGUSR1 90 s before the limit)
    requeue_signal:
      _target_: signal.Signals.__getitem__
      _args_: [SIGUSR1]
