"""Print README's table of the bundled experts from the demonstrations' own metadata.

    python docs/expert_table.py
"""
from importlib import resources

import nail_jax as nj

rows = ["| env | obs / act dims | expert return (mean ± std over demos) | random return | trainer | env steps | "
        "training wall time | device |", "|---|---|---|---|---|---|---|---|"]
for p in sorted(resources.files("nail_jax").joinpath("demos").iterdir()):
    if not p.name.endswith(".npz"):
        continue
    m = nj.data.load(str(p)).metadata
    t = m.get("expert_training", {})
    trainer = t.get("trainer", "PD controller (analytic)")
    steps = f"{t['train_env_steps']:,}" if "train_env_steps" in t else "–"
    wall = f"{t['train_wall_s'] / 60:.0f} min" if "train_wall_s" in t else "–"
    device = t.get("train_device", "–")
    if len(t.get("train_segments", [])) > 1:  # trained on several devices: say which part ran where
        wall = " + ".join(f"{s['wall_s'] / 60:.0f} min" for s in t["train_segments"])
        device = " + ".join(f"{s['device']} ({s['env_steps'] / 1e6:.0f}M steps)" for s in t["train_segments"])
    rows.append(f"| {m['env']} | {m['obs_dim']} / {m['act_dim']} | {m['expert_return_mean']:.1f} ± "
                f"{m['expert_return_std']:.1f} ({m['num_trajectories']}) | {m['random_return']:.1f} | {trainer} | "
                f"{steps} | {wall} | {device} |")
print("\n".join(rows))
