"""Success on the training layouts against episodes per (task, layout), one line per policy, from the ladder's
committed reports (reports/ladder-N/report.csv): `python3 plot_ladder.py` writes ladder.png beside it (matplotlib)."""
import csv, os, re
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

here = os.path.dirname(os.path.abspath(__file__))
rungs = {}
for d in sorted(os.listdir(os.path.join(here, "reports"))):
    m = re.fullmatch(r"ladder-(\d+)", d)
    if not m:
        continue
    with open(os.path.join(here, "reports", d, "report.csv")) as f:
        for r in csv.DictReader(f):
            if r["task"] == "all" and r["split"] == "train":
                rungs.setdefault(r["variant"], {})[int(m.group(1))] = (
                    100 * float(r["success"]), 100 * float(r["ci_lo"]), 100 * float(r["ci_hi"]))
fig, ax = plt.subplots(figsize=(8, 5))
for v, pts in sorted(rungs.items()):
    xs = sorted(pts)
    ys = [pts[x][0] for x in xs]
    lo = [pts[x][0] - pts[x][1] for x in xs]
    hi = [pts[x][2] - pts[x][0] for x in xs]
    style = {"blind": dict(lw=2.5, color="black"), "state": dict(lw=2.5, color="grey", ls="--")}.get(
        v, dict(lw=1, alpha=0.8))
    ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=v, **style)
ax.set_xscale("log")
ax.set_xlabel("episodes per (task, layout)")
ax.set_ylabel("success on training layouts, % (95% Wilson interval, n = 90)")
ax.set_title("Visual ladder: knob1_on, light_on, rdoor_open x 3 layouts, 128 px, 3 cameras")
ax.legend(fontsize=7, ncol=2)
fig.tight_layout()
fig.savefig(os.path.join(here, "ladder.png"), dpi=110)
print(os.path.join(here, "ladder.png"))
