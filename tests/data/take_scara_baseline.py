# How the scara-* entries of baseline_metrics.json were re-taken (see take_baseline.py): run at commit e41d4eb.
import json, sys, mujoco
orig = mujoco.MjSpec.compile
def compile(self, *a, **k):
    self.option.noslip_iterations = 20
    self.option.noslip_tolerance = 1e-15
    return orig(self, *a, **k)
mujoco.MjSpec.compile = compile
import ffbench
from ffbench import resources
print(ffbench.__file__)
out = {}
for p in resources.shipped_scenarios():
    if not p.stem.startswith("scara"): continue
    r = ffbench.run(ffbench.load(str(p)))
    out[p.stem] = {k: (None if v is None else repr(float(v))) for k, v in r.metrics.items()}
json.dump(out, open(sys.argv[1], "w"), indent=1, sort_keys=True)
