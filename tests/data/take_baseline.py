# How tests/data/baseline_metrics.json was taken: at commit e41d4eb, before the one-engine change (issue 17),
# every shipped scenario and example scenario run with `ffbench.run`, each metric as repr(float).
# Run: python tests/data/take_baseline.py OUT.json (from the repository root).
import json, sys, math
from pathlib import Path
import ffbench
from ffbench import resources
out = {}
paths = resources.shipped_scenarios() + sorted(Path("examples").glob("*.toml"))
for p in paths:
    s = ffbench.load(str(p))
    try:
        r = ffbench.run(s)
        m = {k: (None if v is None else (repr(float(v)))) for k, v in r.metrics.items()}
        out[p.stem if p.parent.name == "scenarios" else "examples/" + p.stem] = m
    except Exception as e:
        out[p.stem] = {"error": f"{type(e).__name__}: {e}"}
    print(p.stem, flush=True)
Path(sys.argv[1]).write_text(json.dumps(out, indent=1, sort_keys=True))
