"""The paper table so far: compare's cells plus DSPv2's one-command recipe run (same demos and seeds).

python table_so_far.py /path/to/compare/out/comparison.json > comparison.md
"""

import json
import sys
from pathlib import Path

from dspv2.evaluation.compare import comparison_markdown

RESULTS = Path(__file__).resolve().parents[1]
RECIPE = RESULTS / "quickstart_2026-12-24_two_stage_one_command"
SETTINGS = ("original", "spatial", "light")

res = json.loads(Path(sys.argv[1]).read_text())
task = res["tasks"]["PickAndPlace"]
dspv2 = {
    "evals": {s: {"stages": json.loads((RECIPE / f"eval_{s}.json").read_text())["stages"]} for s in SETTINGS}
}
done = {m: r for m, r in task.items() if set(SETTINGS) <= set(r["evals"])}
res["tasks"]["PickAndPlace"] = {"dspv2 (CPU recipe)": dspv2, **done}
print(comparison_markdown(res))
