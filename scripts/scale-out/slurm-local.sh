#!/usr/bin/env bash
# A throw-away single-node Slurm (munged + slurmctld + slurmd) for tests, run as root.
# Everything (config, munge key and socket, state, spool, logs, pid files) lives in STATE_DIR;
# nothing under /etc is read or written.
#
#   scripts/scale-out/slurm-local.sh available        # exit 0 iff the binaries are installed
#   scripts/scale-out/slurm-local.sh start STATE_DIR  # prints: export SLURM_CONF=STATE_DIR/slurm.conf
#   scripts/scale-out/slurm-local.sh stop STATE_DIR   # idempotent
#   scripts/scale-out/slurm-local.sh requeue STATE_DIR JOB  # JOB: 12_1 (a task) or 12 (all)
#       scontrol requeue, then restart it in ~3 s instead of Slurm's 120 s (see cmd_requeue)
#
# Install (Debian 12, Slurm 22.05):
#   DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
#       slurmctld slurmd slurm-client munge
#
# Submitting scripts/scale-out/slurm-array.sh on this node (no GPU, 2 CPUs) needs its
# resource requests overridden on the command line (command-line flags beat #SBATCH lines):
#   sbatch --gpus=0 --cpus-per-task=1 --mem=100M --time=10 --output=DIR/%A_%a.out \
#       --array=0-1 --wait scripts/scale-out/slurm-array.sh PLAN OUT
# Ports: SLURM_LOCAL_CTLD_PORT (default 6817), SLURM_LOCAL_SLURMD_PORT (default 6818).
set -euo pipefail

SLURM_BINS=(munged slurmctld slurmd sbatch squeue sinfo scontrol scancel)
WAIT_S=${SLURM_LOCAL_WAIT_S:-60}

die() { echo "slurm-local: $*" >&2; exit 1; }

cmd_available() {
    local missing=() b
    for b in "${SLURM_BINS[@]}"; do
        command -v "$b" >/dev/null 2>&1 || [[ -x /usr/sbin/$b ]] || missing+=("$b")
    done
    if ((${#missing[@]})); then
        echo "slurm-local: missing: ${missing[*]} (apt-get install slurmctld slurmd slurm-client munge)" >&2
        return 1
    fi
}

# absolute path, created; refuse characters slurm.conf / munge options cannot take
state_dir() {
    local d=${1:?STATE_DIR}
    mkdir -p "$d"
    d=$(cd "$d" && pwd -P)
    [[ $d =~ ^[A-Za-z0-9._/+-]+$ ]] || die "STATE_DIR must be a plain path: $d"
    echo "$d"
}

pid_alive() { [[ -n ${1:-} ]] && kill -0 "$1" 2>/dev/null; }
pid_of() { if [[ -s $1 ]]; then tr -dc 0-9 <"$1"; fi; }

# processes started by this instance carry SLURM_LOCAL_STATE=<dir> in their environment
# (munged, slurmctld, slurmd and the slurmstepd processes slurmd spawns)
instance_pids() {
    local d=$1 p
    for p in /proc/[0-9]*; do
        [[ ${p#/proc/} == "$$" ]] && continue
        { tr '\0' '\n' <"$p/environ"; } 2>/dev/null | grep -qxF "SLURM_LOCAL_STATE=$d" && echo "${p#/proc/}"
    done
    return 0
}

write_conf() {
    local d=$1 host cpus mem
    host=$(hostname -s)
    # what this machine really has (slurmd drains a node configured with more)
    local hw; hw=$(/usr/sbin/slurmd -C | head -1)
    cpus=$(sed -n 's/.* CPUs=\([0-9]*\).*/\1/p' <<<"$hw")
    mem=$(sed -n 's/.* RealMemory=\([0-9]*\).*/\1/p' <<<"$hw")
    [[ -n $cpus && -n $mem ]] || die "cannot parse slurmd -C: $hw"
    cat >"$d/slurm.conf" <<EOF
# written by scripts/scale-out/slurm-local.sh
ClusterName=grasplab-ci
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=${SLURM_LOCAL_CTLD_PORT:-6817}
SlurmdPort=${SLURM_LOCAL_SLURMD_PORT:-6818}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$d/munge/munge.socket
StateSaveLocation=$d/state
SlurmdSpoolDir=$d/spool
SlurmctldPidFile=$d/run/slurmctld.pid
SlurmdPidFile=$d/run/slurmd.pid
SlurmctldLogFile=$d/log/slurmctld.log
SlurmdLogFile=$d/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
PlugStackConfig=$d/plugstack.conf
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
SwitchType=switch/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=1
ReturnToService=2
JobRequeue=1
# reject at submit what this node can never run (else it pends forever, Reason=PartitionConfig)
EnforcePartLimits=ALL
# sbatch --wait polls at 2 s while MinJobAge <= 5 (2, 8, 32 s back-off otherwise);
# finished jobs then leave squeue/scontrol after 5-65 s
MinJobAge=${SLURM_LOCAL_MIN_JOB_AGE:-5}
KillWait=5
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=30
MessageTimeout=10
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=ci Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
    : >"$d/plugstack.conf"
}

start_munged() {
    local d=$1
    mkdir -p "$d/munge"
    chmod 700 "$d/munge"
    if [[ ! -s $d/munge/munge.key ]]; then
        (umask 077; dd if=/dev/urandom of="$d/munge/munge.key" bs=1024 count=1 status=none)
    fi
    pid_alive "$(pid_of "$d/munge/munged.pid")" && return 0
    rm -f "$d/munge/munge.socket" "$d/munge/munge.socket.lock"
    # --force: run as root and accept a socket dir under a world-writable /tmp
    env SLURM_LOCAL_STATE="$d" /usr/sbin/munged --force \
        --key-file="$d/munge/munge.key" --socket="$d/munge/munge.socket" \
        --pid-file="$d/munge/munged.pid" --log-file="$d/munge/munged.log" \
        --seed-file="$d/munge/munged.seed"
    local i
    for ((i = 0; i < 50; i++)); do
        [[ -S $d/munge/munge.socket ]] && return 0
        sleep 0.1
    done
    cat "$d/munge/munged.log" >&2 || true
    die "munged did not come up"
}

cmd_start() {
    cmd_available || exit 1
    local d; d=$(state_dir "$1")
    local t0=$SECONDS
    mkdir -p "$d/state" "$d/spool" "$d/run" "$d/log"
    write_conf "$d"
    export SLURM_CONF=$d/slurm.conf
    start_munged "$d"
    # daemonize by themselves and write their pid files
    pid_alive "$(pid_of "$d/run/slurmctld.pid")" ||
        env SLURM_LOCAL_STATE="$d" /usr/sbin/slurmctld -f "$SLURM_CONF"
    pid_alive "$(pid_of "$d/run/slurmd.pid")" ||
        env SLURM_LOCAL_STATE="$d" /usr/sbin/slurmd -f "$SLURM_CONF" -N "$(hostname -s)"
    local state=""
    while ((SECONDS - t0 < WAIT_S)); do
        state=$(sinfo -h -N -o '%T' 2>/dev/null | head -1) || true
        [[ $state == idle ]] && break
        # a node left down/drained by an earlier run in the same STATE_DIR
        if [[ $state == down* || $state == drain* ]]; then
            scontrol update nodename="$(hostname -s)" state=resume >/dev/null 2>&1 || true
        fi
        sleep 0.5
    done
    if [[ $state != idle ]]; then
        echo "slurm-local: node not idle after ${WAIT_S}s (state: ${state:-none}); logs:" >&2
        tail -n 20 "$d/log/slurmctld.log" "$d/log/slurmd.log" >&2 || true
        cmd_stop "$d" >&2 || true
        exit 1
    fi
    echo "slurm-local: up in $((SECONDS - t0))s" >&2
    echo "export SLURM_CONF=$SLURM_CONF"
}

stop_pids() { # pid files: TERM them together, KILL what is left after 10 s
    local f pid pids=() i
    for f in "$@"; do
        pid=$(pid_of "$f")
        if pid_alive "$pid"; then
            kill -TERM "$pid" 2>/dev/null || true
            pids+=("$pid")
        fi
    done
    for ((i = 0; i < 100; i++)); do
        local alive=0
        for pid in "${pids[@]}"; do pid_alive "$pid" && alive=1; done
        ((alive)) || break
        sleep 0.1
    done
    for pid in "${pids[@]}"; do
        if pid_alive "$pid"; then kill -KILL "$pid" 2>/dev/null || true; fi
    done
    rm -f "$@"
}

cmd_stop() {
    local d=${1:?STATE_DIR}
    [[ -d $d ]] || return 0
    d=$(cd "$d" && pwd -P)
    export SLURM_CONF=$d/slurm.conf
    # cancel whatever is still queued or running so slurmstepd and the jobs exit
    if [[ -f $SLURM_CONF ]] && pid_alive "$(pid_of "$d/run/slurmctld.pid")"; then
        local jobs; jobs=$(timeout 10 squeue -h -o %A 2>/dev/null | sort -u) || true
        if [[ -n $jobs ]]; then
            # shellcheck disable=SC2086
            timeout 10 scancel $jobs 2>/dev/null || true
            local i
            for ((i = 0; i < 40; i++)); do
                [[ -z $(timeout 5 squeue -h -o %A 2>/dev/null) ]] && break
                sleep 0.5
            done
        fi
    fi
    stop_pids "$d/run/slurmd.pid" "$d/run/slurmctld.pid"
    stop_pids "$d/munge/munged.pid"
    # anything of this instance still alive (a slurmstepd, a daemon whose pid file was lost)
    local left; left=$(instance_pids "$d")
    if [[ -n $left ]]; then
        # shellcheck disable=SC2086
        kill -TERM $left 2>/dev/null || true
        sleep 1
        left=$(instance_pids "$d")
        # shellcheck disable=SC2086
        if [[ -n $left ]]; then kill -KILL $left 2>/dev/null || true; fi
    fi
    rm -f "$d/munge/munge.socket" "$d/munge/munge.socket.lock"
    return 0
}

# Requeue running JOB and let it start again within ~3 s. Slurm gives a requeued job
# BeginTime = now + ~120 s once it has finished COMPLETING (scontrol hold/release does not
# clear it, and an update made while it is still COMPLETING is overwritten). That delay also
# guards a real race: slurmd revokes the job's credential at the kill with 1 s resolution and
# refuses ("Job N already killed, do not launch batch job") a relaunch of the same job id
# whose credential is from that same second, and the task then ends FAILED, not requeued.
# So: wait for PENDING, then StartTime=now+2, then wait until it runs again.
cmd_requeue() {
    local d; d=$(state_dir "$1")
    local job=${2:?JOB}
    export SLURM_CONF=$d/slurm.conf
    scontrol requeue "$job"
    local t0=$SECONDS st updated=0
    while ((SECONDS - t0 < WAIT_S)); do
        st=$(squeue -h -j "$job" -o '%T %r' 2>/dev/null) || true
        if grep -q 'COMPLETING' <<<"$st"; then
            :
        elif grep -q 'PENDING' <<<"$st"; then
            if ((!updated)) && grep -q 'BeginTime' <<<"$st"; then
                scontrol update jobid="$job" StartTime=now+2
                updated=1
            fi
        else
            return 0 # running again (or already finished)
        fi
        sleep 0.2
    done
    die "requeue: $job not restarted after ${WAIT_S}s: $st"
}

case ${1:-} in
available) cmd_available ;;
start) cmd_start "${2:?usage: $0 start STATE_DIR}" ;;
stop) cmd_stop "${2:?usage: $0 stop STATE_DIR}" ;;
requeue) cmd_requeue "${2:?usage: $0 requeue STATE_DIR JOB}" "${3:?usage: $0 requeue STATE_DIR JOB}" ;;
*) echo "usage: $0 available | start STATE_DIR | stop STATE_DIR | requeue STATE_DIR JOB" >&2; exit 2 ;;
esac
