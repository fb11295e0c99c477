#!/usr/bin/env bash
# A one-node SLURM cluster with job accounting on localhost, for `make test-cluster`.
#
#   bash scripts/cluster/slurm.sh up       # install what is missing (apt-get, as root), start every daemon
#   bash scripts/cluster/slurm.sh down     # cancel every job, stop every daemon (pid files), keep the files
#   bash scripts/cluster/slurm.sh status   # which daemons are alive
#   bash scripts/cluster/slurm.sh env      # `export SLURM_CONF=...`: what clients (sbatch, sacct, submitit) need
#
# Both `up` and `down` are idempotent. Everything (configs, munge key and socket, MariaDB data,
# SLURM state, logs, pid files) lives under one directory, $OPI_CLUSTER_DIR (default
# /tmp/opi-slurm); no port or socket of a system-wide SLURM/MariaDB/munge is used.
#
# Why accounting (slurmdbd + MariaDB): submitit reads job states with `sacct`. Without it a job
# killed from outside Python (scancel, OOM, time limit) never reports a state and the launching
# process waits forever.
set -euo pipefail

DIR=${OPI_CLUSTER_DIR:-${TMPDIR:-/tmp}/opi-slurm}
ETC=$DIR/etc
RUN=$DIR/run
LOG=$DIR/log
PORT_BASE=${OPI_CLUSTER_PORT_BASE:-16817} # slurmctld, slurmd, slurmdbd, mariadb: 4 consecutive ports
CTLD_PORT=$PORT_BASE
SLURMD_PORT=$((PORT_BASE + 1))
DBD_PORT=$((PORT_BASE + 2))
DB_PORT=$((PORT_BASE + 3))
MUNGE_SOCKET=$DIR/munge/munge.socket.2
DB_SOCKET=$DIR/mysql/mysqld.sock
NODE=$(hostname -s)
CLUSTER=opi
PARTITION=debug
export SLURM_CONF=$ETC/slurm.conf

say() { echo "slurm.sh: $*" >&2; }
die() {
    say "error: $*"
    exit 1
}

# The daemons in start order; `down` stops them in reverse.
DAEMONS=(munged mariadbd slurmdbd slurmctld slurmd)

pidfile() { # munged writes as user munge: its files live in its own directory
    if [[ $1 == munged ]]; then echo "$DIR/munge/munged.pid"; else echo "$RUN/$1.pid"; fi
}

pid_of() { # the live pid recorded for daemon $1, else nothing
    local file pid
    file=$(pidfile "$1")
    [[ -s $file ]] || return 0
    pid=$(tr -dc 0-9 <"$file")
    [[ -n $pid ]] && kill -0 "$pid" 2>/dev/null && echo "$pid"
    return 0
}

wait_for() { # wait_for SECONDS WHAT COMMAND...: poll COMMAND every 0.5 s
    local seconds=$1 what=$2
    shift 2
    local end=$((SECONDS + seconds))
    until "$@" >/dev/null 2>&1; do
        ((SECONDS < end)) || die "$what did not come up in ${seconds}s; logs: $LOG"
        sleep 0.5
    done
}

install_packages() {
    local missing=()
    command -v slurmctld >/dev/null || missing+=(slurm-wlm)
    command -v slurmdbd >/dev/null || missing+=(slurmdbd)
    command -v munged >/dev/null || missing+=(munge)
    command -v mariadbd >/dev/null || missing+=(mariadb-server)
    ((${#missing[@]})) || return 0
    [[ $(id -u) == 0 ]] || die "missing ${missing[*]}: run as root (it apt-get installs them) or install them"
    say "installing ${missing[*]}"
    apt-get update -qq
    # policy-rc.d-less containers would start the system-wide services: we start our own below.
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

write_configs() {
    mkdir -p "$ETC" "$RUN" "$LOG" "$DIR/state" "$DIR/spool" "$DIR/munge" "$DIR/mysql"
    # The node line as slurmd sees the hardware (a config above it would drain the node).
    local hw
    hw=$(slurmd -C | head -1 | sed "s/^NodeName=[^ ]*//")
    cat >"$ETC/slurm.conf" <<EOF
# Written by scripts/cluster/slurm.sh: a one-node cluster on localhost.
ClusterName=$CLUSTER
SlurmctldHost=$NODE(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$RUN/slurmctld.pid
SlurmdPidFile=$RUN/slurmd.pid
SlurmctldLogFile=$LOG/slurmctld.log
SlurmdLogFile=$LOG/slurmd.log
# No cgroups in a container: track processes by parent pid, no task binding.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
# A cancelled job gets SIGTERM, then SIGKILL 5 s later (default 30 s).
KillWait=5
# Accounting: what lets sacct (and so submitit) see CANCELLED, TIMEOUT, OUT_OF_MEMORY.
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=127.0.0.1
AccountingStoragePort=$DBD_PORT
# For slurmdbd connections this names the munge socket (not a password).
AccountingStoragePass=$MUNGE_SOCKET
JobAcctGatherType=jobacct_gather/linux
JobAcctGatherFrequency=30
JobCompType=jobcomp/none
NodeName=$NODE NodeAddr=127.0.0.1 $hw State=UNKNOWN
PartitionName=$PARTITION Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
    cat >"$ETC/slurmdbd.conf" <<EOF
# Written by scripts/cluster/slurm.sh.
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
DbdHost=localhost
DbdAddr=127.0.0.1
DbdPort=$DBD_PORT
SlurmUser=root
PidFile=$RUN/slurmdbd.pid
LogFile=$LOG/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StoragePort=$DB_PORT
StorageUser=slurm
StoragePass=slurm
StorageLoc=slurm_acct_db
EOF
    chmod 600 "$ETC/slurmdbd.conf" # slurmdbd refuses a readable one (it holds the DB password)
}

start_munged() {
    chown munge:munge "$DIR/munge"
    chmod 711 "$DIR/munge" # clients need to reach the socket
    if [[ ! -s $DIR/munge/munge.key ]]; then
        dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
        chown munge:munge "$DIR/munge/munge.key"
        chmod 400 "$DIR/munge/munge.key"
    fi
    runuser -u munge -- munged --socket="$MUNGE_SOCKET" --key-file="$DIR/munge/munge.key" \
        --pid-file="$DIR/munge/munged.pid" --log-file="$DIR/munge/munged.log" --seed-file="$DIR/munge/munged.seed"
    wait_for 20 munged munge --socket="$MUNGE_SOCKET" -n
}

start_mariadbd() {
    if [[ ! -d $DIR/mysql/data/mysql ]]; then
        mariadb-install-db --user=root --datadir="$DIR/mysql/data" --skip-test-db >"$LOG/mariadb-install.log" 2>&1 ||
            die "mariadb-install-db failed: $LOG/mariadb-install.log"
    fi
    # setsid + nohup: the server outlives this script and no terminal signal reaches it.
    setsid nohup mariadbd --no-defaults --user=root --datadir="$DIR/mysql/data" --socket="$DB_SOCKET" \
        --port="$DB_PORT" --bind-address=127.0.0.1 --pid-file="$RUN/mariadbd.pid" \
        --log-error="$LOG/mariadbd.log" --innodb-buffer-pool-size=256M --innodb-lock-wait-timeout=900 </dev/null >/dev/null 2>&1 &
    wait_for 60 mariadbd mariadb --no-defaults --socket="$DB_SOCKET" -u root -e "select 1"
    mariadb --no-defaults --socket="$DB_SOCKET" -u root -e "
        CREATE USER IF NOT EXISTS 'slurm'@'127.0.0.1' IDENTIFIED BY 'slurm';
        CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY 'slurm';
        GRANT ALL ON slurm_acct_db.* TO 'slurm'@'127.0.0.1';
        GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost';"
}

start_slurmdbd() {
    slurmdbd # reads slurmdbd.conf beside $SLURM_CONF, daemonises, writes its pid file
    wait_for 60 slurmdbd sacctmgr -n list cluster
    if [[ -z $(sacctmgr -n -P list cluster format=cluster where cluster=$CLUSTER) ]]; then
        sacctmgr -i add cluster "$CLUSTER" >/dev/null
    fi
}

start_slurmctld() {
    slurmctld -f "$SLURM_CONF"
    wait_for 30 slurmctld scontrol ping
}

node_ready() { sinfo -h -n "$NODE" -o %t | grep -qE '^(idle|mix|alloc)'; }

start_slurmd() {
    slurmd -f "$SLURM_CONF" -N "$NODE"
    wait_for 60 "slurmd (node $NODE idle)" node_ready
}

cmd_up() {
    install_packages
    write_configs
    local d
    for d in "${DAEMONS[@]}"; do
        if [[ -n $(pid_of "$d") ]]; then
            say "$d already running (pid $(pid_of "$d"))"
        else
            say "starting $d"
            "start_$d"
        fi
    done
    # A node left DOWN/DRAINED by an earlier unclean stop.
    node_ready || scontrol update nodename="$NODE" state=resume
    wait_for 30 "node $NODE" node_ready
    say "up: partition $PARTITION on $NODE; clients need: export SLURM_CONF=$SLURM_CONF"
}

stop_daemon() {
    local name=$1 pid
    pid=$(pid_of "$name")
    [[ -n $pid ]] || return 0
    say "stopping $name (pid $pid)"
    kill -TERM "$pid" 2>/dev/null || true
    local end=$((SECONDS + 30))
    while kill -0 "$pid" 2>/dev/null; do
        if ((SECONDS >= end)); then
            say "$name ignored SIGTERM for 30 s: SIGKILL"
            kill -KILL "$pid" 2>/dev/null || true
        fi
        sleep 0.2
    done
    rm -f "$(pidfile "$name")"
}

cmd_down() {
    # Jobs first: a job step (slurmstepd and its python) outlives slurmd.
    if [[ -n $(pid_of slurmctld) ]]; then
        scancel --full --partition="$PARTITION" 2>/dev/null || true
        local end=$((SECONDS + 60))
        while [[ -n $(squeue -h -p "$PARTITION" -o %i 2>/dev/null) ]] && ((SECONDS < end)); do
            sleep 0.5
        done
    fi
    local i
    for ((i = ${#DAEMONS[@]} - 1; i >= 0; i--)); do
        stop_daemon "${DAEMONS[i]}"
    done
    say "down (files kept in $DIR)"
}

cmd_status() {
    local d pid rc=0
    for d in "${DAEMONS[@]}"; do
        pid=$(pid_of "$d")
        if [[ -n $pid ]]; then echo "$d running (pid $pid)"; else
            echo "$d stopped"
            rc=1
        fi
    done
    return $rc
}

case ${1:-} in
up) cmd_up ;;
down) cmd_down ;;
status) cmd_status ;;
env) echo "export SLURM_CONF=$SLURM_CONF" ;;
*)
    echo "usage: $0 up|down|status|env   (state in \$OPI_CLUSTER_DIR, now $DIR)" >&2
    exit 2
    ;;
esac
