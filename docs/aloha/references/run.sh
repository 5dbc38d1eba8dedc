#!/bin/bash
# the ALOHA references: every held-out configuration and the seen one it pairs with (same object, other hand; put_in_box: the seen egg)
cd /work/main
TASKS=$(.venv/bin/python -c "
from contextflow.sim_clients.aloha_suites import load_splits
s = load_splits(); u = [n for v in s.values() for n in v['unseen']]
pair = {'put_in_box/red_egg/right': 'put_in_box/white_egg/right'}
other = lambda n: pair.get(n) or n.rsplit('/', 1)[0] + ('/right' if n.endswith('/left') else '/left')
print(' '.join(u + [other(n) for n in u]))")
echo "$TASKS"
for P in expert replay; do
  OMP_NUM_THREADS=1 nice -n 10 .venv/bin/contextflow-eval --policy $P --sim aloha --tasks $TASKS --trials 10 --seed 7 --out docs/aloha/references/$P
done
