#!/usr/bin/env bash
# End-to-end test of scripts/slurm/ on a real, throw-away, one-node Slurm on this machine.
#
#   bash scripts/slurm/test-slurm.sh          (as root; called by .ci/run)
#
# 1. Installs Debian's slurm-wlm and munge when missing (apt-get, non-interactive).
# 2. Starts a private munged, slurmctld and slurmd: config, key, sockets, state, logs and pid
#    files all in one temporary directory, on free ports, so nothing of the machine's own set-up
#    is used or touched.
# 3. Submits the job array (3 tasks) and the dependent index+verify job through submit.sh on
#    fixtures/tabletop with --frames-per-shard 2 (3 shards), waits for them (bounded) and checks
#    that the merged bank equals a single-process run byte for byte, index.json included.
# 4. Kill and resubmit: on a larger synthetic dataset (scripts/make_fixtures.py), SIGKILLs array
#    task 1 (scancel --signal=KILL --full) once it has finished a shard, checks that no file under
#    a final name is truncated, resubmits task 1 alone (VIEWBANK_ARRAY=1), and checks that the
#    rerun kept the finished shards (bytes and inode unchanged, shards_kept >= 1 in its --json
#    summary) and that the bank equals a single-process run byte for byte.
# Then stops the daemons it started, by the pids in their pid files, and removes the directory
# (also on failure or interrupt). Exits non-zero with a "test-slurm: FAIL: ..." line on any failure.
#
# Environment: VIEWBANK (binary under test; default target/debug/viewbank, built with
# `cargo build -p viewbank` when missing), SLURM_TEST_TIMEOUT (seconds to wait for each set of
# jobs, default 300), SLURM_TEST_KILL_FRAMES (frames of the kill dataset, default 48).
set -euo pipefail
cd "$(dirname "$0")/../.."
repo=$PWD
started=$(date +%s)

say() { echo "test-slurm: $*" >&2; }
fail() {
  echo "test-slurm: FAIL: $*" >&2
  exit 1
}

[ "$(id -u)" = 0 ] || fail "must run as root (it installs packages and starts munged, slurmctld and slurmd)"
timeout_s=${SLURM_TEST_TIMEOUT:-300}
kill_frames=${SLURM_TEST_KILL_FRAMES:-48}

# --- the binary under test -----------------------------------------------------------------
VIEWBANK=${VIEWBANK:-target/debug/viewbank}
if [ ! -x "$VIEWBANK" ]; then
  say "building $VIEWBANK (cargo build -p viewbank)"
  cargo build -p viewbank
  [ -x "$VIEWBANK" ] || fail "no executable $VIEWBANK after cargo build -p viewbank"
fi
VIEWBANK=$(realpath "$VIEWBANK")
export VIEWBANK

# --- packages ------------------------------------------------------------------------------
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null \
  || ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurm-wlm and munge (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  timeout 600 apt-get update -qq || fail "apt-get update failed"
  timeout 600 apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null \
    || fail "apt-get install slurm-wlm munge failed"
fi
for c in munged munge unmunge slurmctld slurmd sbatch squeue scontrol scancel sinfo; do
  command -v "$c" >/dev/null || fail "$c not found after installing slurm-wlm and munge"
done

# --- private daemons, always stopped -------------------------------------------------------
work=$(mktemp -d /tmp/viewbank-slurm.XXXXXX)
chmod 700 "$work"
export SLURM_CONF=$work/slurm.conf

# Stops the daemon whose pid is in $1 if that pid is still the program $2 (pids can be reused).
stop_pid_file() {
  local file=$1 prog=$2 pid i
  [ -s "$file" ] || return 0
  pid=$(tr -dc 0-9 <"$file")
  [ -n "$pid" ] || return 0
  # Debian's binaries are /usr/sbin/slurmctld-wlm etc.: compare the process name.
  [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$prog" ] || return 0
  kill -TERM "$pid" 2>/dev/null || return 0
  for i in $(seq 50); do
    kill -0 "$pid" 2>/dev/null || return 0
    sleep 0.2
  done
  say "$prog (pid $pid) did not stop on SIGTERM; sending SIGKILL"
  kill -KILL "$pid" 2>/dev/null || true
}

cleanup() {
  local rc=$?
  trap - EXIT INT TERM
  trap '' PIPE # a closed stderr must not stop the clean-up
  set +e
  if [ "$rc" -ne 0 ]; then
    say "--- logs (exit code $rc)"
    for f in "$work"/slurmctld.log "$work"/slurmd.log "$work"/munge/munged.log "$work"/*.slurm-logs/*; do
      [ -f "$f" ] || continue
      echo "----- $f (last 30 lines)" >&2
      tail -n 30 "$f" >&2
    done
  fi
  if [ -s "$work/slurmctld.pid" ]; then
    # Our jobs only: SLURM_CONF points at the private controller.
    timeout 20 scancel --full --quiet --signal=KILL --state=RUNNING --user=root 2>/dev/null
    timeout 20 scancel --quiet --user=root 2>/dev/null
    for _ in $(seq 25); do
      [ -z "$(timeout 5 squeue -h -o %i 2>/dev/null)" ] && break
      sleep 0.2
    done
  fi
  stop_pid_file "$work/slurmd.pid" slurmd
  stop_pid_file "$work/slurmctld.pid" slurmctld
  stop_pid_file "$work/munge/munged.pid" munged
  rm -rf "$work"
  if [ "$rc" -eq 0 ]; then
    say "passed in $(($(date +%s) - started)) s"
  fi
  exit "$rc"
}
trap cleanup EXIT
trap 'fail "interrupted"' INT TERM

# A TCP port nobody listens on.
free_port() {
  local p
  for p in $(shuf -i 20000-60000 -n 100); do
    if ! (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then
      echo "$p"
      return 0
    fi
  done
  fail "no free TCP port found"
}

wait_for() { # wait_for SECONDS DESCRIPTION COMMAND...
  local limit=$1 what=$2 t0
  shift 2
  t0=$(date +%s)
  until "$@"; do
    [ $(($(date +%s) - t0)) -lt "$limit" ] || fail "timed out after ${limit} s waiting for $what"
    sleep 0.2
  done
}

say "munged, slurmctld and slurmd in $work"
mkdir -p "$work/munge" "$work/state" "$work/spool"
chmod 700 "$work/munge"
dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$work/munge/munge.key"
socket=$work/munge/munge.socket
munged --force --socket="$socket" --key-file="$work/munge/munge.key" \
  --log-file="$work/munge/munged.log" --pid-file="$work/munge/munged.pid" \
  --seed-file="$work/munge/munged.seed" || fail "munged did not start"
wait_for 20 "munged's pid file" test -s "$work/munge/munged.pid"
munge -S "$socket" -n | unmunge -S "$socket" | grep -q 'STATUS: *Success' \
  || fail "munge -n | unmunge does not say STATUS: Success"

host=$(hostname -s)
cpus=$(nproc)
cat >"$SLURM_CONF" <<CONF
ClusterName=viewbank-test
SlurmctldHost=${host}(127.0.0.1)
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=${socket}
StateSaveLocation=${work}/state
SlurmdSpoolDir=${work}/spool
SlurmctldPidFile=${work}/slurmctld.pid
SlurmdPidFile=${work}/slurmd.pid
SlurmctldLogFile=${work}/slurmctld.log
SlurmdLogFile=${work}/slurmd.log
SlurmdParameters=config_overrides
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
MinJobAge=600
NodeName=${host} NodeAddr=127.0.0.1 CPUs=${cpus} State=UNKNOWN
PartitionName=test Nodes=${host} Default=YES MaxTime=INFINITE State=UP
CONF
slurmctld -f "$SLURM_CONF" || fail "slurmctld did not start"
wait_for 30 "slurmctld's pid file" test -s "$work/slurmctld.pid"
slurmd -f "$SLURM_CONF" -N "$host" || fail "slurmd did not start"
wait_for 30 "slurmd's pid file" test -s "$work/slurmd.pid"
node_idle() { [ "$(sinfo -h -N -o %t 2>/dev/null | head -n 1)" = idle ]; }
wait_for 60 "node $host to be idle in sinfo" node_idle
say "one-node Slurm up: $host, $cpus CPUs ($(sinfo -V))"

# --- helpers on jobs -----------------------------------------------------------------------
job_field() { # job_field JOBID FIELD: e.g. JobState of one job (or array task 12_1)
  scontrol -o show job "$1" 2>/dev/null | tr ' ' '\n' | sed -n "s/^$2=//p" | head -n 1
}
# Waits until job $1 (every task of an array) has left the queue's pending/running states.
job_done() {
  local states
  states=$(scontrol -o show job "$1" 2>/dev/null | tr ' ' '\n' | sed -n 's/^JobState=//p')
  [ -n "$states" ] || return 1
  ! grep -qE '^(PENDING|CONFIGURING|RUNNING|COMPLETING|SUSPENDED|REQUEUED|RESIZING)$' <<<"$states"
}
expect_completed() { # every task of job $1 COMPLETED with exit code 0:0
  local line id state code
  while read -r line; do
    id=$(tr ' ' '\n' <<<"$line" | sed -n 's/^JobId=//p')
    state=$(tr ' ' '\n' <<<"$line" | sed -n 's/^JobState=//p')
    code=$(tr ' ' '\n' <<<"$line" | sed -n 's/^ExitCode=//p')
    [ "$state" = COMPLETED ] && [ "$code" = 0:0 ] \
      || fail "job $id ($2) ended $state with exit code $code"
  done < <(scontrol -o show job "$1")
}
same_bank() { # same_bank A B: the same files with the same bytes
  diff -r --brief "$1" "$2" >&2 || fail "$3: $2 differs from the single-process bank $1"
  [ -f "$2/index.json" ] || fail "$3: no index.json in $2"
}

# --- 1. the array on the fixtures equals one process --------------------------------------
t0=$(date +%s)
"$VIEWBANK" generate fixtures/tabletop --out "$work/single" --frames-per-shard 2 -q
ids=$(bash scripts/slurm/submit.sh fixtures/tabletop "$work/bank" 3 --frames-per-shard 2) \
  || fail "submit.sh failed"
read -r array_job index_job <<<"$ids"
wait_for "$timeout_s" "array job $array_job and index job $index_job" job_done "$index_job"
wait_for 30 "array job $array_job" job_done "$array_job"
expect_completed "$array_job" "generate array"
expect_completed "$index_job" "index + verify"
grep -q '^ok: ' "$work/bank.slurm-logs/index-$index_job.out" \
  || fail "viewbank verify did not print ok: in index-$index_job.out"
[ "$(ls "$work"/bank.slurm-logs/generate-"${array_job}"_*.err | wc -l)" = 3 ] \
  || fail "expected logs of 3 array tasks"
same_bank "$work/single" "$work/bank" "3-task array"
say "ok: 3-task array + index/verify job == single process, byte for byte ($(ls "$work/bank" | tr '\n' ' '), $(($(date +%s) - t0)) s)"

# --- 2. SIGKILL one task mid-run, resubmit it ----------------------------------------------
t0=$(date +%s)
[ -x .venv/bin/python ] || bash scripts/setup-venv.sh
.venv/bin/python scripts/make_fixtures.py --out "$work/ds" --frames "$kill_frames" \
  --width 320 --height 240 >/dev/null
# One thread and one frame a shard: task 1 has 1/3 of the frames to do, one shard after another,
# so the kill lands mid-run. The reference may use every core: threads do not change the bytes.
flags=(--frames-per-shard 1 --threads 1 --quiet --json)
"$VIEWBANK" generate "$work/ds" --out "$work/single2" --frames-per-shard 1 --quiet
# Task 1 of 3 makes shards 1, 4, 7, ...
ids=$(bash scripts/slurm/submit.sh "$work/ds" "$work/bank2" 3 "${flags[@]}") || fail "submit.sh failed"
read -r array_job index_job <<<"$ids"
task_running() { [ "$(job_field "${array_job}_1" JobState)" = RUNNING ]; }
wait_for "$timeout_s" "array task ${array_job}_1 to run" task_running
t1=$(date +%s)
until [ -e "$work/bank2/shard-00001.safetensors" ]; do # poll fast: the task has a few seconds left
  [ $(($(date +%s) - t1)) -lt "$timeout_s" ] || fail "timed out waiting for task 1's first shard"
  sleep 0.02
done
# SIGKILL the task's viewbank process, found by the pid Slurm reports for the task. (In Slurm 22.05
# `scancel --signal=KILL` is a plain cancel: SIGTERM first, SIGKILL after KillWait; and
# `scancel --batch --signal=KILL` kills only the batch shell, whose viewbank child then runs on
# under proctrack/linuxproc.)
task_job=$(job_field "${array_job}_1" JobId) # listpids wants the task's own numeric job id
vb_pid=
for pid in $(scontrol listpids "$task_job" 2>/dev/null | awk 'NR > 1 {print $1}'); do
  [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = viewbank ] && vb_pid=$pid
done
[ -n "$vb_pid" ] || fail "no viewbank process in scontrol listpids $task_job (task ${array_job}_1)"
kill -KILL "$vb_pid"
wait_for "$timeout_s" "array job $array_job" job_done "$array_job"
state=$(job_field "${array_job}_1" JobState)
code=$(job_field "${array_job}_1" ExitCode)
if [ "$state" = COMPLETED ]; then
  fail "task ${array_job}_1 finished before the SIGKILL landed (raise SLURM_TEST_KILL_FRAMES)"
fi
# The batch script exits with 128 + 9 when its viewbank dies of SIGKILL.
[ "$state" = FAILED ] && [ "$code" = 137:0 ] \
  || fail "task ${array_job}_1 should have failed with exit code 137:0 (SIGKILL), got $state $code"
say "task ${array_job}_1: viewbank (pid $vb_pid) SIGKILLed; the task ended $state, exit code $code"
for t in 0 2; do
  [ "$(job_field "${array_job}_$t" JobState)" = COMPLETED ] || fail "task ${array_job}_$t did not complete"
done
wait_for 60 "index job $index_job to be cancelled" job_done "$index_job"
[ "$(job_field "$index_job" JobState)" = CANCELLED ] \
  || fail "index job $index_job should be cancelled after a failed task, is $(job_field "$index_job" JobState)"
[ ! -e "$work/bank2/index.json" ] || fail "index.json exists although task 1 was killed"
# No truncated file under a final name: viewbank index --allow-partial reads every shard present
# and fails on a header that does not parse or a size other than the one the header implies.
"$VIEWBANK" index "$work/bank2" --allow-partial -q || fail "a shard under a final name is unreadable after the kill"
rm "$work/bank2/index.json"
ls -a "$work/bank2" | grep -q '\.tmp-' && say "the killed task left temporary files: $(ls -a "$work/bank2" | grep '\.tmp-' | tr '\n' ' ')"
kept=()
for f in "$work"/bank2/shard-*.safetensors; do
  s=$(basename "$f" .safetensors)
  s=$((10#${s#shard-}))
  # Task 1 of 3 owns the contiguous shard range [S/3, 2S/3) (viewbank's --partition rule).
  [ "$s" -ge $((kill_frames / 3)) ] && [ "$s" -lt $((2 * kill_frames / 3)) ] && kept+=("$f")
done
[ ${#kept[@]} -ge 1 ] || fail "the killed task left no finished shard"
[ ${#kept[@]} -lt $(((kill_frames + 1) / 3)) ] || fail "the killed task had finished all its shards"
before=$(stat -c '%n %i %s' "${kept[@]}"; sha256sum "${kept[@]}")

ids=$(VIEWBANK_ARRAY=1 VIEWBANK_AFTER="afterany:$array_job" \
  bash scripts/slurm/submit.sh "$work/ds" "$work/bank2" 3 "${flags[@]}") || fail "resubmitting task 1 failed"
read -r array_job2 index_job2 <<<"$ids"
wait_for "$timeout_s" "resubmitted task ${array_job2}_1 and index job $index_job2" job_done "$index_job2"
expect_completed "$array_job2" "resubmitted task 1"
expect_completed "$index_job2" "index + verify after the resubmission"
summary=$work/bank2.slurm-logs/generate-${array_job2}_1.out
kept_n=$(grep -o '"shards_kept": *[0-9]*' "$summary" | grep -o '[0-9]*$' || true)
[ -n "$kept_n" ] || fail "no shards_kept in the resubmitted task's --json summary ($summary)"
[ "$kept_n" -ge 1 ] || fail "the resubmitted task kept $kept_n shards, expected >= 1"
[ "$kept_n" = "${#kept[@]}" ] || fail "the resubmitted task kept $kept_n shards, ${#kept[@]} were finished"
after=$(stat -c '%n %i %s' "${kept[@]}"; sha256sum "${kept[@]}")
[ "$before" = "$after" ] || fail "the shards finished before the kill were rewritten"
same_bank "$work/single2" "$work/bank2" "killed and resubmitted array"
say "ok: SIGKILLed task 1 after ${#kept[@]} shard(s), resubmitted it: kept $kept_n, bank == single process, byte for byte ($(($(date +%s) - t0)) s)"
