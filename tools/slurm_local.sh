#!/usr/bin/env bash
# A single-node Slurm on this machine (Debian's slurm-wlm: munged, slurmctld, slurmd), for the
# render-farm test to submit a job's generated scripts to (README, "Render farms"). Idempotent:
# it starts only what is not running and returns once the node is idle. Needs root (slurmd runs
# jobs as their user) and no systemd: the daemons are started directly. Job accounting, cgroups
# and task binding are off, so it runs in a container.
#
# The config goes to /etc/slurm/slurm.conf only if there is none; one written by someone else is
# left alone and this script refuses, so a machine's real Slurm is never reconfigured. State and
# logs go to $SLURM_LOCAL_STATE (default /var/tmp/stylecity-slurm).
set -euo pipefail
state="${SLURM_LOCAL_STATE:-/var/tmp/stylecity-slurm}"
conf=/etc/slurm/slurm.conf
marker="# Written by stylecity's tools/slurm_local.sh"
stop="to stop it: kill \$(cat $state/slurmd.pid) \$(cat $state/slurmctld.pid)"
if [ "$(id -u)" -ne 0 ]; then
  exec sudo SLURM_LOCAL_STATE="$state" "$0" "$@"
fi
for b in munged slurmctld slurmd sinfo sbatch; do
  command -v "$b" >/dev/null || {
    echo "slurm_local: $b not found; tools/setup.sh installs slurm-wlm" >&2
    exit 1
  }
done
if [ -e "$conf" ] && ! grep -qxF "$marker" "$conf"; then
  echo "slurm_local: $conf exists and was not written here; refusing to reconfigure this" \
    "machine's Slurm (remove it, or run the farm test against that cluster)" >&2
  exit 1
fi
mkdir -p "$state/ctld" "$state/spool"
node="$(hostname -s)"
if [ ! -e "$conf" ]; then
  # The node as slurmd sees it: its real CPUs and memory, or slurmd refuses to register.
  hw="$(slurmd -C | head -n 1)"
  mkdir -p /etc/slurm
  tmp="$(mktemp /etc/slurm/.slurm.conf.XXXXXX)"
  cat >"$tmp" <<EOF
$marker
# State and logs: $state.
ClusterName=stylecity
SlurmctldHost=$node
SlurmUser=root
AuthType=auth/munge
# No cgroups in a container: processes are tracked by their parent, tasks are not bound.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
StateSaveLocation=$state/ctld
SlurmdSpoolDir=$state/spool
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/slurmctld.log
SlurmdLogFile=$state/slurmd.log
$hw State=UNKNOWN
PartitionName=local Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
  chmod 644 "$tmp"
  mv "$tmp" "$conf"
fi
running() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }
if [ ! -s /etc/munge/munge.key ]; then
  # Debian's munge package makes the key on install; a copied image may lack it.
  mungekey --create --keyfile /etc/munge/munge.key
  chown munge:munge /etc/munge/munge.key
  chmod 400 /etc/munge/munge.key
fi
if ! running /run/munge/munged.pid; then
  mkdir -p /run/munge
  chown munge:munge /run/munge
  runuser -u munge -- munged
fi
running "$state/slurmctld.pid" || slurmctld
running "$state/slurmd.pid" || slurmd
# The node registers within seconds; a node left down by an earlier crash is resumed.
for _ in $(seq 60); do
  s="$(sinfo -h -n "$node" -o %T 2>/dev/null || true)"
  case "$s" in
    idle | mixed | allocated) echo "slurm_local: node $node is $s; $stop"; exit 0 ;;
    down* | drain*) scontrol update nodename="$node" state=resume 2>/dev/null || true ;;
  esac
  sleep 1
done
echo "slurm_local: node $node did not come up (state '${s:-none}'); see $state/*.log" >&2
exit 1
