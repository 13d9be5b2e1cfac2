"""Read the CSV written by `consensus importance` and compare each modality's importance before and
after the first fingertip contact of every episode.

    consensus importance policy.json --noise-sigma 0.1 --out imp/
    python examples/read_importance.py imp/importance.csv
"""

import csv
import sys
from collections import defaultdict

rows = list(csv.DictReader(open(sys.argv[1] if len(sys.argv) > 1 else "imp/importance.csv")))
modalities = [c[len("importance_"):] for c in rows[0] if c.startswith("importance_")]
by_episode = defaultdict(list)
for r in rows:
    by_episode[r["episode"]].append(r)

for ep, er in by_episode.items():
    onset = next((int(r["step"]) for r in er if r["in_contact"] == "True"), None)
    print(f"episode {ep} (seed {er[0]['seed']}): first contact at step {onset}")
    for m in modalities:
        pre = [float(r[f"importance_{m}"]) for r in er if onset is None or int(r["step"]) < onset]
        post = [float(r[f"importance_{m}"]) for r in er if onset is not None and int(r["step"]) >= onset]
        fmt = lambda v: f"{sum(v) / len(v):.4f}" if v else "   -  "
        print(f"  {m:10s} before contact {fmt(pre)}   after contact {fmt(post)}")
