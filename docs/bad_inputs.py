"""Print the message nail_jax gives for each bad input of docs/reliability.md's table.

    python docs/bad_inputs.py
Each case here is also asserted by a test (named in the table).
"""
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import nail_jax as nj  # noqa: E402
from nail_jax import checkpoint  # noqa: E402
from experiments.common import run  # noqa: E402
from tests.helpers import synthetic_dataset  # noqa: E402


def message(fn):
    try:
        out = fn()
    except Exception as e:  # noqa: BLE001
        return f"{type(e).__name__}: {e}"
    return out if isinstance(out, str) else "(no error)"


def cli(argv, algorithm="onail"):
    import contextlib
    import io

    from experiments.online_common import build_parser

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            run(algorithm, "", argv, parser=build_parser(algorithm, "") if algorithm != "onail" else None)
        except SystemExit:
            pass
    return err.getvalue().strip().splitlines()[-1]


d = tempfile.mkdtemp()
ds = synthetic_dataset()
nan_obs = ds.transitions.obs.copy()
nan_obs[3, 1] = np.nan
wide = ds.transitions.action * 3
path = os.path.join(d, "d.npz")
nj.data.save(ds, path)
blob = open(path, "rb").read()
open(os.path.join(d, "trunc.npz"), "wb").write(blob[: len(blob) // 2])
open(os.path.join(d, "empty.npz"), "wb").write(b"")
nj.data.save(synthetic_dataset(obs_dim=5), os.path.join(d, "dim5.npz"))
os.makedirs(os.path.join(d, "run"))
open(os.path.join(d, "run", "config.json"), "w").write("{}")
os.makedirs(os.path.join(d, "started"))
open(os.path.join(d, "started", "config.json"), "w").write(
    '{"algorithm": "onail", "argv": ["--env=pointmass"], "train_config": {"eval_every": 1}}')
open(os.path.join(d, "bad.hdf5"), "wb").write(b"not hdf5")
checkpoint.save(os.path.join(d, "ckpt.msgpack"), {"w": np.ones(3, np.float32)})
expert = open(nj.data.bundled_path("hopper").replace(".npz", "_expert.msgpack"), "rb").read()
open(os.path.join(d, "cut.msgpack"), "wb").write(expert[:100])
os.environ["MINARI_DATASETS_PATH"] = d
import nail_jax.data_formats  # noqa: E402,F401
import nail_jax.online  # noqa: E402,F401
TESTS = {'obs dim differs from the environment': 'test_data::test_validation_errors_name_the_problem', 'obs dim differs (CLI)': 'test_cli::test_cli_errors_name_the_problem[obs_dim]', 'NaN in a dataset': 'test_data::test_validation_errors_name_the_problem, test_cli::…[nan]', 'actions outside [-1, 1]': 'test_data::test_validation_errors_name_the_problem, test_cli::…[action_bounds]', 'empty dataset': 'test_data::test_validation_errors_name_the_problem', 'truncated file': 'test_data::test_file_errors', 'empty file': 'test_data::test_file_errors', 'wrong array rank': 'test_data::test_validation_errors_name_the_problem', 'unknown environment': 'test_cli::…[unknown_env]', 'unknown algorithm': 'test_offline::test_config_errors', 'unknown hyperparameter': 'test_offline::test_config_errors', 'negative learning rate': 'test_offline::test_config_errors', 'gamma outside [0, 1)': 'test_offline::test_config_errors', 'batch larger than the dataset': 'test_offline::test_make_train_rejects_bad_inputs', '--num-demos larger than the dataset': 'test_data::test_select_trajectories_by_seed, test_cli::…[too_many_demos]', 'no bundled demos for an env': 'test_data::test_file_errors', 'output dir holds another run': 'test_cli::test_cli_tiny_run_writes_all_outputs', '--resume of a folder with no run': 'test_resume::test_checkpoint_errors', '--resume with a flag other than the length': 'test_resume::test_a_resume_takes_only_a_new_length_and_pins_the_evaluation_cadence', 'D4RL file that is not hdf5': 'test_ecosystem::test_d4rl_hdf5_mapping', 'Minari dataset that is not there': 'test_ecosystem::test_minari_export_and_load_round_trip', 'AIRL from demonstrations without actions': 'test_online::test_airl_needs_expert_actions', 'estimator the algorithm lacks': 'test_online::test_airl_needs_expert_actions', 'SAC hyperparameter out of range (online)': 'test_online::test_online_config_errors_name_the_field_before_tracing', 'count flag below 1 (CLI)': 'test_cli::test_online_cli_refuses_counts_below_one_when_parsing', 'negative seed': 'test_offline::test_negative_seeds_are_refused_by_name', 'negative seed (CLI)': 'test_cli::test_cli_refuses_bad_seeds_and_counts_when_parsing', 'truncated policy file': 'test_cli::test_saved_policy_loads_and_acts', 'checkpoint passed as a policy': 'test_cli::test_saved_policy_loads_and_acts', 'NaN or inf hyperparameter': 'test_online::test_online_config_errors_name_the_field_before_tracing, test_ppo::test_ppo_config_errors_name_the_field'}
cases = [
    ("obs dim differs from the environment", lambda: nj.data.validate(ds, obs_dim=27)),
    ("obs dim differs (CLI)", lambda: cli([f"--env={d}/dim5.npz", f"--output-dir={d}/o1"])),
    ("NaN in a dataset", lambda: nj.data.validate(nj.Dataset(ds.transitions._replace(obs=nan_obs), ds.metadata))),
    ("actions outside [-1, 1]", lambda: nj.data.validate(nj.Dataset(ds.transitions._replace(action=wide), ds.metadata))),
    ("empty dataset", lambda: nj.data.validate(ds.take(np.zeros(len(ds), bool)))),
    ("truncated file", lambda: nj.data.load(f"{d}/trunc.npz")),
    ("empty file", lambda: nj.data.load(f"{d}/empty.npz")),
    ("wrong array rank", lambda: nj.data.validate(nj.Dataset(ds.transitions._replace(obs=ds.transitions.obs[:, 0]), ds.metadata))),
    ("unknown environment", lambda: nj.envs.make_env("antt")),
    ("unknown algorithm", lambda: nj.make_update_fn("gail_offline", 3, 1)),
    ("unknown hyperparameter", lambda: nj.make_update_fn("onail", 3, 1, critic_stepz=3)),
    ("negative learning rate", lambda: nj.make_update_fn("onail", 3, 1, actor_lr=-0.1)),
    ("gamma outside [0, 1)", lambda: nj.make_update_fn("valuedice", 3, 1, gamma=1.0)),
    ("batch larger than the dataset", lambda: nj.make_train(nj.TrainConfig(algo=nj.ONAILConfig(batch_size=10_000)), ds)),
    ("--num-demos larger than the dataset", lambda: nj.data.select_trajectories(ds, 7)),
    ("no bundled demos for an env", lambda: nj.load_demos("humanoid")),
    ("output dir holds another run", lambda: cli(["--env=pointmass", f"--output-dir={d}/run"])),
    ("--resume of a folder with no run", lambda: cli(["--resume", f"{d}/nowhere"])),
    ("--resume with a flag other than the length", lambda: cli(["--resume", f"{d}/started", "--seed=3"])),
    ("D4RL file that is not hdf5", lambda: nj.data.load(f"{d}/bad.hdf5")),
    ("Minari dataset that is not there", lambda: nj.data_formats.load_minari("nail_jax/absent-v0")),
    ("AIRL from demonstrations without actions", lambda: nj.online.make_train(
        nj.online.OnlineConfig(algorithm="airl", observation="state"), nj.envs.make_env("pointmass"),
        nj.Dataset(nj.load_demos("pointmass").transitions._replace(action=None), {}))),
    ("estimator the algorithm lacks", lambda: nj.online.make_train(
        nj.online.OnlineConfig(algorithm="airl", estimator="kliep"), nj.envs.make_env("pointmass"),
        nj.load_demos("pointmass"))),
    ("SAC hyperparameter out of range (online)", lambda: nj.online.make_train(
        nj.online.OnlineConfig(sac=nj.rl.sac.SACConfig(buffer_size=0)), nj.envs.make_env("pointmass"),
        nj.load_demos("pointmass"))),
    ("count flag below 1 (CLI)", lambda: cli(["--env=pointmass", "--num-envs=0"], algorithm="nail")),
    ("negative seed", lambda: nj.data.select_trajectories(ds, 2, seed=-1)),
    ("negative seed (CLI)", lambda: cli(["--env=pointmass", "--seed=-1"])),
    ("truncated policy file", lambda: nj.load_policy(f"{d}/cut.msgpack")),
    ("checkpoint passed as a policy", lambda: nj.load_policy(f"{d}/ckpt.msgpack")),
    ("NaN or inf hyperparameter", lambda: nj.online.make_train(
        nj.online.OnlineConfig(disc_lr=float("inf")), nj.envs.make_env("pointmass"), nj.load_demos("pointmass"))),
]
print("| bad input | message | test |")
print("|---|---|---|")
for name, fn in cases:
    msg = message(fn).replace(d, "<tmp>").replace("|", "\\|")
    print(f"| {name} | {msg} | {TESTS[name]} |")
