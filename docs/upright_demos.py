"""The bundled halfcheetah demonstrations without the episodes that flip onto the back (CPU, seconds).

    python docs/upright_demos.py OUT.npz

Two of the 50 bundled demonstrations have the torso's pitch beyond +-pi/2 at some steps (README, "How the
drops look"). This writes the other 48 as a dataset that every CLI reads through `--env=OUT.npz`, to ask
whether NAIL's flips come from those two: its density ratio log q/p~ rewards the states that the expert
visits and the agent does not, and the expert's rare flips are such states while the agent runs upright.
The normaliser (`expert_return_mean`) stays the expert policy's, over all 50 episodes, so that scores
compare with the runs on the full set; the selection's own mean is kept beside it.
"""
import sys

import numpy as np

from nail_jax import data


def main(out: str, env: str = "halfcheetah") -> None:
    ds = data.load_demos(env)
    t = ds.transitions
    ids = np.unique(t.episode_id)
    flipped = np.array([np.any(np.abs(t.obs[t.episode_id == i, 1]) > np.pi / 2) for i in ids])
    keep = ds.take(np.isin(t.episode_id, ids[~flipped]))
    returns = np.asarray(ds.metadata["trajectory_returns"])
    keep.metadata.update(num_trajectories=int((~flipped).sum()), trajectory_returns=returns[~flipped].tolist(),
                         selected_episodes=ids[~flipped].tolist(), dropped_episodes=ids[flipped].tolist(),
                         selection="episodes whose torso pitch stays within +-pi/2 (docs/upright_demos.py)",
                         selection_return_mean=float(returns[~flipped].mean()))
    data.save(keep, out)
    print(f"wrote {out}: {keep.metadata['num_trajectories']} of {ids.size} episodes, dropped {ids[flipped].tolist()} "
          f"(returns {', '.join(f'{r:.1f}' for r in returns[flipped])})")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
