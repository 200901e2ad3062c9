"""An online run's program and state, rebuilt from its folder: the loading step the docs/ scripts share."""
from typing import Any, NamedTuple

import numpy as np

from experiments import common, online_common, resume
from nail_jax import checkpoint


class Run(NamedTuple):
    args: Any  # the run's CLI arguments, as its config.json recorded them
    experiment: Any  # online_common.setup's result: .program, .env_name, ...
    carry: Any  # the online carry, every leaf with the seed axis first
    env_step: int  # the env step per seed at which the checkpoint was written


def load(run_dir: str, checkpoint_path: str | None = None, algorithm: str | None = None) -> Run:
    """The run in `run_dir` (an `experiments.nail|airl|gail` output folder; `algorithm`: the one its config.json
    names unless given) with its state read from `checkpoint_path` (default: the folder's checkpoint.msgpack, or a
    copy of it taken while the run went on)."""
    algorithm = algorithm or resume.read_run_config(run_dir)["algorithm"]
    parser = online_common.build_parser(algorithm, "")
    args = parser.parse_args(resume.resume_argv(run_dir, algorithm, parser))
    exp = online_common.setup(algorithm, args)
    _, keys, data = common.seed_inputs(args, exp.program)
    carry, extra = checkpoint.load(checkpoint_path or f"{run_dir}/checkpoint.msgpack",
                                   common.carry_shape_of(exp.program, keys, data))
    return Run(args, exp, carry, int(np.asarray(extra["history"][-1]["env_steps"]).reshape(-1)[0]))
