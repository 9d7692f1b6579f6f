"""The precision probe of trained policies: how their reaches end, and the actor against its critic.

    python benchmarks/precision_probe.py runs/ur5e                          # a run directory (its checkpoint)
    python benchmarks/precision_probe.py learn-params.npz --runs 0 1 2      # runs saved by sweep.py --save-params
    python benchmarks/precision_probe.py runs/ur5e --backend kinematic --episodes 256

Runs :func:`ddpg_jax.evaluate.precision.run_probe` on each policy (the evaluation's fixed pairs, the run's own
task, backend and evaluation seed unless given) and writes one JSON (per run: end modes, the
near-goal comparison, continuations, counterfactuals) and one PNG per run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def load_npz_runs(path: Path) -> list[dict]:
    """The runs of a ``sweep.py --save-params`` file: label, seed, robot, train config and the
    ``policy`` / ``critic`` / ``hparams`` leaves (keyed by their tree paths)."""
    import numpy as np

    with np.load(path) as data:
        runs = json.loads(bytes(data["runs.json"]).decode())
        for i, run in enumerate(runs):
            run["leaves"] = {k.split("/", 1)[1]: np.asarray(data[k]) for k in data.files if k.startswith(f"{i}/")}
    return runs


def _fill(abstract, leaves: dict, part: str):
    """``abstract``'s pytree with the saved leaves of ``part`` (matched by tree path)."""
    import jax

    flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    values = []
    for key_path, leaf in flat:
        key = f"{part}/{jax.tree_util.keystr(key_path)}"
        if key not in leaves:
            raise ValueError(f"the saved run has no {key}; it was saved by another version of the networks")
        values.append(leaves[key].astype(leaf.dtype).reshape(leaf.shape))
    return jax.tree_util.tree_unflatten(treedef, values)


def make_probe(config, backend: str, probe_config):
    """(probe, learner) for the runs of ``config``'s network layout on ``backend``: the probe's
    programs compile once and serve every run of that layout (:func:`networks`)."""
    import jax.numpy as jnp

    from ddpg_jax.evaluate import evaluation
    from ddpg_jax.evaluate.precision import PrecisionProbe
    from ddpg_jax.learn.trainer import make_env_for, make_learner

    learner = make_learner(config)
    env = evaluation.eval_env(make_env_for(config).robot, config.env_config(), backend)

    def actor(nets, obs):
        return learner.policy(nets["policy"], obs, nets["lhp"])

    def q(nets, obs, action):
        return jnp.min(learner.q_values(nets["critic"], obs, action, nets["lhp"]), axis=0)

    return PrecisionProbe(env, actor, q, probe_config), learner


def networks(learner, policy, critic, hparams: dict) -> dict:
    """The probe's ``nets`` of one run: its policy and critic (learner layout), the update's values
    of its run parameters and its action exponent."""
    import jax.numpy as jnp

    from ddpg_jax.learn.trainer import learner_hparams

    hp = {k: jnp.asarray(v, jnp.float32) for k, v in hparams.items()}
    return {
        "policy": policy,
        "critic": critic,
        "lhp": learner_hparams(learner, hp),
        "exponent": hp.get("action_exponent", jnp.float32(1.0)),
    }


def layout_key(config) -> str:
    """What a probe's programs depend on: every field that is not a run parameter, and whether the
    networks scale their input."""
    from ddpg_jax.core import utils
    from ddpg_jax.learn.config import RUN_FIELDS

    return json.dumps([utils.json_safe({k: v for k, v in config.flat().items() if k not in RUN_FIELDS}), config.pos_error_gain == 1.0])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", type=Path, help="a run directory, or a .npz of sweep.py --save-params")
    p.add_argument("--runs", type=int, nargs="*", default=None, help="which runs of a .npz (default: all)")
    p.add_argument("--backend", default=None, choices=["mjx", "rigid", "kinematic"], help="default: each run's own")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--name", default=None, help="the results' name (default: precision-<source stem>)")
    p.add_argument("--out-dir", default="benchmarks/results")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes={args.episodes} is not allowed: a positive integer")
    if not args.source.exists():
        p.error(f"{args.source}: no such run directory or .npz")

    import jax

    from benchmarks._common import device_info, save_results
    from ddpg_jax.core import utils
    from ddpg_jax.evaluate.precision import ProbeConfig, plot_probe, run_probe
    from ddpg_jax.runs import rundir

    utils.enable_compilation_cache()
    items = []
    if args.source.suffix == ".npz":
        from ddpg_jax.learn.config import preset_config
        from ddpg_jax.learn.trainer import make_learner

        runs = load_npz_runs(args.source)
        chosen = range(len(runs)) if args.runs is None else args.runs
        for i in chosen:
            if not 0 <= i < len(runs):
                p.error(f"--runs {i} is not allowed: the file holds runs 0-{len(runs) - 1}")
            run = runs[i]
            fields = {k: v for k, v in run["train_config"].items() if k not in ("preset",)}
            fields["hidden"] = tuple(fields["hidden"])
            fields["critic_hidden"] = tuple(fields.get("critic_hidden") or ())
            config = preset_config(run["train_config"].get("preset", "default"), **fields)
            learner = make_learner(config)
            init = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
            policy = _fill(init.actor, run["leaves"], "policy")
            critic = _fill(init.critic, run["leaves"], "critic")
            hparams = {
                k.strip("[]'"): float(v) for k, v in ((k.split("/", 1)[1], v) for k, v in run["leaves"].items() if k.startswith("hparams/"))
            }
            items.append((f"{i}: {run['robot']} {run['label']} seed {run['seed']}", config, policy, critic, hparams))
    else:
        from ddpg_jax.learn import parallel
        from ddpg_jax.learn.trainer import Trainer
        from ddpg_jax.runs import checkpoint

        try:
            config = rundir.load_trainer_config(args.source)
            if config.seeds > 1:
                raise rundir.several_runs_error(args.source, "probe")
        except rundir.RunDirError as err:
            p.error(str(err))
        trainer = Trainer(config)
        state, step = checkpoint.restore(args.source, "state", parallel.abstract_state(trainer))
        hparams = {k: float(v) for k, v in jax.device_get(state.hparams).items()}
        items.append((f"{args.source} step {step}", trainer.config, trainer.policy_actor(state), state.learner.critic, hparams))

    name = args.name or f"precision-{args.source.stem}"
    out = {"source": str(args.source), "runs": []}
    probes = {}
    for label, config, policy, critic, hparams in items:
        backend = args.backend or config.backend
        key = (layout_key(config), backend)
        if key not in probes:
            probes[key] = make_probe(config, backend, ProbeConfig(episodes=args.episodes, seed=config.eval_seed))
        probe, learner = probes[key]
        print(f"{label} ({config.robot}, {backend}, {args.episodes} pairs)", flush=True)
        result = run_probe(probe, networks(learner, policy, critic, hparams))
        arrays = result.pop("arrays", {})
        out["runs"].append({"label": label, "backend": backend, **result})
        path = save_results(name, out, args.out_dir, info=device_info())
        plot_probe({**result, "arrays": arrays}, path.with_name(f"{path.stem}-{len(out['runs']) - 1}.png"), title=label)
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
