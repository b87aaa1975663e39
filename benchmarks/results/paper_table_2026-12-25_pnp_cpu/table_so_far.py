"""The paper table so far: compare's cells plus DSPv2's one-command recipe run (same demos, seeds, executor)."""
import json, sys
from pathlib import Path
from dspv2.evaluation.compare import comparison_markdown
R = Path("/work/main/benchmarks/results")
Q = R / "quickstart_2026-12-24_two_stage_one_command"
res = json.load(open(sys.argv[1]))
task = res["tasks"]["PickAndPlace"]
dspv2 = {"evals": {s: {"stages": json.load(open(Q / f"eval_{s}.json"))["stages"]} for s in ("original", "spatial", "light")}}
done = {m: r for m, r in task.items() if {"original", "spatial", "light"} <= set(r["evals"])}
res["tasks"]["PickAndPlace"] = {"dspv2 (CPU recipe)": dspv2, **done}
print(comparison_markdown(res))
