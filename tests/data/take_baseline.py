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
# The SCARA scenarios (scara-*) were re-taken at the same commit e41d4eb with the friction solver that
# makes stiction hold (noslip 20 passes to a tolerance of 1e-15, the defaults since issue 18; before: 3 passes
# to MuJoCo's 1e-6, which let the shoulder creep 8e-6 rad/s) and today's models/scara/scara.xml (its stiff friction
# constraint) copied into that checkout: tests/data/take_scara_baseline.py patches MjSpec.compile to set
# spec.option.noslip_iterations = 20 and noslip_tolerance = 1e-15 on every model the old code compiled.
