#!/bin/bash
# after.sh PID CAND...: wait for PID to end, then run the candidates one after another at 1 thread
pid=$1; shift
while kill -0 $pid 2>/dev/null; do sleep 10; done
exec experiments/adapt4/chain.sh 1 "$@"
