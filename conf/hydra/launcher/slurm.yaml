# Slurm through submitit (the `sweep` extra: pip install -e '.[sweep]'). Every job of a sweep becomes
# one task of a Slurm job array, submitted with sbatch from the machine you run this on:
#   python -m rl4eng.train -m hydra/launcher=slurm env=battery,tank algo=dqn,ppo seed=0,1,2,3,4
#   python -m rl4eng.train -m hydra/launcher=slurm hydra.launcher.partition=cpu hydra.launcher.timeout_min=240 ...
# Try the same path on this machine first with hydra/launcher=submitit_local (same keys, no sbatch).
# Every key of submitit_slurm can be overridden (`--cfg hydra` prints them all); the ones below
# are those a cluster usually needs, with defaults that fit one rl4eng run.
defaults:
  - submitit_slurm
  - _self_

# Slurm partition (sbatch -p); null: the cluster's default partition.
partition: null
# Wall-clock limit of each run in minutes (sbatch -t); Slurm kills a run past it.
timeout_min: 120
# CPU cores per run. One is enough: a run uses `threads` torch threads (default 1) and steps its
# vectorised plants in the same process.
cpus_per_task: 1
# GPUs per run: 0 for the default device=cpu; set 1 together with device=cuda.
gpus_per_node: 0
# Memory per run in GB (a run with the default budgets needs well under 2 GB).
mem_gb: 4
# Account to charge (sbatch -A); null: your default account.
account: null
# Quality of service (sbatch --qos); null: the partition's default.
qos: null
# At most this many runs of the array run at once (0 or less: no limit).
array_parallelism: 64
# Shell lines run before each run, e.g. ["source .venv/bin/activate"] or ["module load python"].
setup: null
# Any other sbatch option, e.g. {mail-type: END, mail-user: me@example.com}.
additional_parameters: {}
