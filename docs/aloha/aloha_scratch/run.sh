#!/bin/bash
# The recipe aloha's checkpoint served and evaluated as README.md says. CKPT: the folder `make checkpoint RECIPE=aloha`
# writes (recipes/run.py prints it); run from anywhere: bash docs/aloha/aloha_scratch/run.sh CKPT
set -euo pipefail
CKPT=$(realpath "${1:?usage: run.sh CKPT (the folder make checkpoint RECIPE=aloha writes)}")
cd "$(dirname "$0")/../../.."
OMP_NUM_THREADS=1 nice -n 10 .venv/bin/contextflow-serve --ckpt "$CKPT" --port 8778 --torch-threads 1 > "${TMPDIR:-/tmp}/aloha_scratch_serve.log" 2>&1 &
SERVER=$!
sleep 20
TASKS=$(.venv/bin/python -c "
from contextflow.sim_clients.aloha_suites import load_splits
s = load_splits(); u = [n for v in s.values() for n in v['unseen']]
pair = {'put_in_box/red_egg/right': 'put_in_box/white_egg/right'}
other = lambda n: pair.get(n) or n.rsplit('/', 1)[0] + ('/right' if n.endswith('/left') else '/left')
print(' '.join(u + [other(n) for n in u]))")
OMP_NUM_THREADS=1 nice -n 10 .venv/bin/contextflow-eval --server ws://127.0.0.1:8778 --sim aloha --tasks $TASKS --trials 2 --seed 7 --out docs/aloha/aloha_scratch
kill $SERVER
