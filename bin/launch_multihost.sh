#!/usr/bin/env bash
# Launch `vocal-jax train` on several hosts (or several processes on one host) as one JAX
# cluster. Every process runs the same command with its own id; process 0 is the coordinator.
#
#   bin/launch_multihost.sh COORDINATOR_HOST:PORT NUM_PROCESSES PROCESS_ID [vocal-jax train args …]
#
# Example, two hosts with GPUs, sharing /data and /runs (a network file system):
#   host A:  bin/launch_multihost.sh 10.0.0.1:1234 2 0 --config kitti --set data.root=/data/kitti --out /runs/kitti
#   host B:  bin/launch_multihost.sh 10.0.0.1:1234 2 1 --config kitti --set data.root=/data/kitti --out /runs/kitti
#
# Example, two CPU processes on this machine (what tests/test_train.py checks, with gloo):
#   bin/launch_multihost.sh 127.0.0.1:1234 2 0 --config synthetic:runlocal --out /tmp/mh &
#   bin/launch_multihost.sh 127.0.0.1:1234 2 1 --config synthetic:runlocal --out /tmp/mh
#
# The same can be given as flags (--coordinator, --num-processes, --process-id) or as the
# environment variables JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID (e.g. from a
# SLURM or Kubernetes job template). train.batch_size is the GLOBAL batch: each process reads
# its share of every global batch, so N processes compute exactly what one process computes.
# Process 0 prepares the data and writes the logs; orbax writes checkpoints from all of them.
set -euo pipefail
if [ $# -lt 3 ]; then
  sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
coordinator=$1 count=$2 id=$3
shift 3
export JAX_COORDINATOR_ADDRESS=$coordinator JAX_NUM_PROCESSES=$count JAX_PROCESS_ID=$id
exec vocal-jax train "$@"
