#!/bin/bash
# run candidates one after another at the given thread count: chain.sh THREADS CAND...
th=$1; shift
for c in "$@"; do
  PYTHONPATH=/work/main nice -n 19 python experiments/adapt4/tune4.py experiments/adapt4/tune4_$c.json $c $th > experiments/adapt4/tune4_$c.log 2>&1
done
