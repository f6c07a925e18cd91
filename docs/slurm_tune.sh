#!/bin/bash
# A hyperparameter search on a SLURM cluster (docs/tuning.md): one allocation, Ray started on every
# node of it, the search driven from the first node with --address auto. Only Ray is started: no SSH
# tunnels, no patched Ray. Submit with:  sbatch docs/slurm_tune.sh configs/search_hafe_r2d2.yaml
#
# Needs: astrofeat installed in $VENV on a path every node sees; --out and the datasets on a shared
# filesystem. Adjust the #SBATCH lines to your site (partition, account, time).
#SBATCH --job-name=astrofeat-tune
#SBATCH --nodes=6
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=1
#SBATCH --cpus-per-task=8
#SBATCH --mem=64G
#SBATCH --time=72:00:00
#SBATCH --output=tune-%j.log
set -euo pipefail

SEARCH_CONFIG=${1:?usage: sbatch docs/slurm_tune.sh SEARCH_CONFIG [OUT]}
OUT=${2:-runs/$(basename "$SEARCH_CONFIG" .yaml)}
VENV=${VENV:-$PWD/.venv}
PORT=${RAY_PORT:-6379}
source "$VENV/bin/activate"

nodes=($(scontrol show hostnames "$SLURM_JOB_NODELIST"))
head=${nodes[0]}
head_ip=$(srun --nodes=1 --ntasks=1 -w "$head" hostname --ip-address | awk '{print $1}')
gpus=${SLURM_GPUS_PER_NODE:-0}
gpus=${gpus##*:}  # "a100:1" -> "1"

# Ray's head on the first node, a worker on every other one; --block keeps each under srun's control
# so the allocation's end stops them.
srun --nodes=1 --ntasks=1 -w "$head" \
    ray start --head --node-ip-address="$head_ip" --port="$PORT" --include-dashboard=false \
    --num-cpus="$SLURM_CPUS_PER_TASK" --num-gpus="$gpus" --block &
sleep 20
for node in "${nodes[@]:1}"; do
    srun --nodes=1 --ntasks=1 -w "$node" \
        ray start --address="$head_ip:$PORT" --num-cpus="$SLURM_CPUS_PER_TASK" --num-gpus="$gpus" --block &
done
sleep 20

# The driver runs here (the first node). A search cut off by the time limit continues with the same
# command plus --resume (submit again with RESUME=1).
extra=()
if [[ "${RESUME:-0}" == 1 ]]; then extra+=(--resume); fi
RAY_ADDRESS="$head_ip:$PORT" astrofeat tune "$SEARCH_CONFIG" --out "$OUT" --address auto \
    --gpus-per-trial 1 --cpus-per-trial "$SLURM_CPUS_PER_TASK" "${extra[@]}"
