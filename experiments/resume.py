"""Resume and extend a run from its folder: the flags it was started with (config.json), the checkpoint that
holds its state, and the one change a resume may make, the run's length.

`python -m experiments.<algorithm> --resume DIR` goes on with DIR's own flags. `--resume DIR --env-steps=N`
(online) or `--resume DIR --iterations=N` (offline) also sets a new length, longer or shorter, of a run killed
mid-way or already finished: the length only says how many chunks of `eval_every` iterations the driver runs,
so the extended run equals one started with that length (its evaluation cadence pinned to the one it has).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from nail_jax import io as nio
from nail_jax.errors import NailError
from nail_jax.versions import describe_changes, pin_command, version_changes

# The flags a resume takes from its own command line: the length (whichever the CLI has) and, for a run over
# several hosts, each process's own coordinates, which one config.json cannot hold for every process.
LENGTH_FLAGS = ("env_steps", "iterations")
PROCESS_FLAGS = ("distributed", "coordinator_address", "num_processes", "process_id")


def read_run_config(run_dir: str) -> dict:
    """A started run's config.json (flags, train config, library versions)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise NailError(f"--resume: expected {path!r}, found no such file. Fix: pass the folder of a started run.")
    with open(path) as f:
        return json.load(f)


def _action(token: str, options: dict):
    name = token.split("=", 1)[0]
    action = options.get(name)
    if action is None and name.startswith("--"):  # an abbreviation: argparse accepted it, so it is unique
        matches = {id(a): a for s, a in options.items() if s.startswith(name)}  # (one action, several strings)
        action = next(iter(matches.values())) if len(matches) == 1 else None
    return action


def option_groups(argv: list[str], parser: argparse.ArgumentParser) -> list[tuple[str | None, list[str]]]:
    """`argv` cut into (destination, tokens) per option of `parser` with its values, however it was spelled:
    `--output-dir=D`, `--output-dir D`, or an abbreviation that argparse took (`--output D`); a token that no
    option takes stands alone, with destination None."""
    options = parser._option_string_actions  # argparse has no public map from an option string to its action
    groups: list[tuple[str | None, list[str]]] = []
    wants = 0  # values the last option still takes (-1: any number, until the next option)
    for token in argv:
        action = _action(token, options)
        if action is not None and (wants >= 0 or token.startswith("--")):
            groups.append((action.dest, [token]))
            nargs = action.nargs
            wants = 0 if "=" in token or nargs == 0 else -1 if nargs in ("+", "*") else (nargs or 1)
        elif wants:
            groups[-1][1].append(token)
            wants = wants - 1 if wants > 0 else -1
        else:
            groups.append((None, [token]))
    return groups


def resume_argv(run_dir: str, algorithm: str, parser: argparse.ArgumentParser,
                given: list[str] = ()) -> list[str]:
    """The flags a run was started with, read from its config.json, pointed at the same folder (`parser`: the
    CLI's). `given`: the resume's own command line, whose length flag (--env-steps or --iterations) and
    per-process flags replace the recorded ones; any other flag there is refused, since the checkpoint holds
    a state of the recorded configuration. A new length pins --eval-every to the run's own, whose online
    default follows the length."""
    cfg = read_run_config(run_dir)
    if cfg.get("algorithm") != algorithm:
        raise NailError(f"--resume: expected a {algorithm} run, found a {cfg.get('algorithm')!r} run in {run_dir!r}. "
                        f"Fix: use python -m experiments.{cfg.get('algorithm')} --resume {run_dir}")
    own = [(d, t) for d, t in option_groups(list(given), parser) if d != "resume"]
    length = [f for f in LENGTH_FLAGS if f in {a.dest for a in parser._actions}]
    other = [" ".join(t) for d, t in own if d not in (*length, *PROCESS_FLAGS)]
    if other:
        flags = ", ".join("--" + f.replace("_", "-") for f in length)
        raise NailError(f"--resume: expected no flags but the run's length ({flags}) beside --resume, found "
                        f"{' '.join(other)}: a resume goes on with the flags {run_dir}/config.json recorded. Fix: "
                        f"drop {'it' if len(other) == 1 else 'them'}, or start a new run in another --output-dir.")
    replaced = {d for d, _ in own}
    kept = [(d, t) for d, t in option_groups(cfg["argv"], parser) if d not in {"output_dir", "overwrite"} | replaced]
    argv = [t for _, tokens in kept for t in tokens]
    if replaced & set(length) and all(d != "eval_every" for d, _ in kept):
        argv.append(f"--eval-every={cfg['train_config']['eval_every']}")
    return argv + [t for _, tokens in own for t in tokens] + [f"--output-dir={run_dir}"]


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def config_changes(recorded: dict, now: dict) -> dict[str, tuple]:
    """{field: (recorded, now)} for the train-config fields (dotted, `sac.gamma`) that both the recorded
    config.json "train_config" and this resume's hold and that differ, compared as config.json writes them.
    A field added to the library since the run started is not compared: its default is what the run had."""
    a, b = _flat(recorded), _flat(nio.json_value(now))
    return {k: (a[k], b[k]) for k in sorted(a.keys() & b.keys()) if not _same(a[k], b[k])}


def check_same_config(run_dir: str, recorded: dict, now: dict) -> bool:
    """Refuse a resume whose train config is not the run's own but for its length (a flag's default that
    changed since the run started, say: its checkpoint would go on under other settings). `recorded`: the
    run's config.json "train_config"; `now`: this resume's. Returns whether the length changed."""
    changes = config_changes(recorded, now)
    # BC's budget of validation blocks is its --iterations; the other algorithms' bc.max_steps is a flag
    length_fields = ("iterations", "bc.max_steps") if now.get("algorithm") == "bc" else ("iterations",)
    other = {k: v for k, v in changes.items() if k not in length_fields}
    if other:
        listed = "; ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in other.items())
        raise NailError(f"--resume: the flags {run_dir}/config.json recorded now give another configuration than "
                        f"the run started with ({listed}), so its checkpoint would go on under other settings. "
                        "Fix: resume with the nail_jax the run started with, or start the run afresh.")
    return "iterations" in changes


def check_length(done: int, num_chunks: int, eval_every: int, steps_per_iteration: int | None = None) -> None:
    """Refuse a new length shorter than what the run has trained: `done` of its chunks of `eval_every`
    iterations, each of `steps_per_iteration` env steps per seed online (--env-steps) or one (--iterations)."""
    if done > num_chunks:
        flag, per = ("--env-steps", eval_every * steps_per_iteration) if steps_per_iteration else (
            "--iterations", eval_every)
        raise NailError(f"--resume: expected {flag} of at least {done * per}, the length of the {done} evaluation "
                        f"intervals this run has trained, found a length of {num_chunks * per}. Fix: pass "
                        f"{flag}={done * per} or more.")


def restore_metrics(metrics_cls, saved: dict):
    """One evaluation point of a checkpoint's metric history as `metrics_cls`; a metric added to the library
    after the checkpoint was written (say OnlineMetrics.prior_weight) is NaN there, so that the run resumes."""
    values = {k: np.asarray(v) for k, v in saved.items()}
    like = next(iter(values.values()))
    return metrics_cls(**{f: values.get(f, np.full(like.shape, np.nan)) for f in metrics_cls._fields})


def load_resume_checkpoint(load, path: str, carry_shape, recorded_versions: dict | None, warn: bool = True):
    """`load(path, carry_shape)` -> (carry, extra) for a resume, told apart by the libraries the run started
    with (config.json's "versions"): where a checkpoint does not fit and a library changed since, the error
    names the change and the pins that restore it (MJX 4.2, say, adds arrays to the environment state that
    4.1 wrote without); where it fits but a library changed, a warning (`warn`) says the rest may differ."""
    changes = version_changes(recorded_versions)
    try:
        carry, extra = load(path, carry_shape)
    except (NailError, ValueError):
        if not changes:
            raise
        fix = pin_command(changes)
        fix = fix + ", then resume again" if fix else "reinstall the versions above"
        raise NailError(f"checkpoint: {path!r} does not fit this installation: the run was started with other "
                        f"library versions ({describe_changes(changes)}), which change the layout of the training "
                        f"state it holds. Fix: {fix}, or start the run afresh with --overwrite.") from None
    if changes and warn:
        print(f"warning: resuming on other library versions than the run started with "
              f"({describe_changes(changes)}); the checkpoint fits, but the rest of the run may differ from an "
              "uninterrupted one", file=sys.stderr)
    return carry, extra
