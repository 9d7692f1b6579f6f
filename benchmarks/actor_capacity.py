"""Can an actor of a given size represent a reaching policy for this arm? A supervised check, no RL.

    python benchmarks/actor_capacity.py                                # UR5e, full joint ranges, 256 x 256
    python benchmarks/actor_capacity.py --hidden 256,256 512,512,512 --sample-fraction 0.25
    python benchmarks/actor_capacity.py --robot aubo_i5 --steps 20000 --joint-features

Reinforcement learning can only find a policy its actor can represent. This benchmark asks that
question apart from RL. The *reference* is a resolved-rate controller built from our jnp
kinematics alone, reading nothing but the observation: the joint angles and the TCP error give
the position Jacobian ``J`` and the step ``dq = -J^T (J J^T + damping^2 I)^-1 e``, and the action
is ``clip(gain * dq / max_step, -1, 1)`` (``max_step`` = velocity limit x control period, the
env's action rule). It is greedy (a local controller, so it has its own local minima) and it is
what an actor must at least be able to imitate.

The data are the states the reference visits on the kinematic twin with exploration noise (half
the envs add Gaussian noise of ``--noise`` to its actions, as DAgger-style data cover the states a
learner drifts into), each labelled with the reference's action. Every actor size of ``--hidden``
(the project's :class:`ddpg_jax.networks.Actor`: Dense-ReLU layers, a tanh output) is fitted by
regression (Adam, cosine learning-rate decay, mean squared action error) and evaluated in closed
loop, exploration off, on the evaluation pairs every trained policy is scored on
(:func:`ddpg_jax.evaluation.make_jax_evaluator`, seed 12345, success = final distance < 2 cm).
An actor that cannot imitate the reference to a success rate will not reach it by RL either, whose
regression target (the critic's gradient) is noisier than the reference's action.

``--joint-features`` feeds the actor sin and cos of the six joint angles next to the observation
(36 inputs): an experiment on the input encoding, not an option of training or export (the
exported actor takes the 24-value observation).

Results: ``<out-dir>/actor_capacity[-<label>]-<device>.json`` with the reference's metrics and,
for each size, the fit loss and the closed-loop metrics at ``--evals`` points of the fit.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import time
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parent.parent
if str(_REPO) not in sys.path:  # run as a script: make `benchmarks` and `ddpg_jax` importable
    sys.path.insert(0, str(_REPO))

from benchmarks import _common  # noqa: E402

NAME = "actor_capacity"
SHOWN = ("success_rate", "final_err", "avg_err")


@dataclasses.dataclass(frozen=True)
class CapacityConfig:
    """Settings of the capacity check."""

    robot: str = "ur5e"
    """Robot name (``robots/<name>``) or a D-H table path."""
    sample_fraction: float = 1.0
    """Starts and goals from this central fraction of each joint's range (the task's option)."""
    hidden: tuple[tuple[int, ...], ...] = ((256, 256),)
    """Actor sizes to fit, one tuple of hidden widths each (the document's actor is 256 x 256)."""
    joint_features: bool = False
    """Feed the actors sin and cos of the joint angles too (an input-encoding experiment)."""
    steps: int = 8000
    """Adam steps per actor."""
    batch_size: int = 2048
    """States per Adam step."""
    lr: float = 1e-3
    """Initial learning rate (cosine decay to 0 over ``steps``)."""
    rollout_envs: int = 256
    """Parallel reference rollouts per data batch."""
    rollout_steps: int = 400
    """Control steps per data batch (auto-reset makes it several episodes)."""
    rollouts: int = 4
    """Data batches: rollout_envs x rollout_steps x rollouts labelled states."""
    noise: float = 0.3
    """Std of the Gaussian noise half the rollout envs add to the reference's actions."""
    gain: float = 0.5
    """Reference: fraction of the resolved-rate step taken per control step."""
    damping: float = 0.05
    """Reference: damping of the least-squares step [m]."""
    eval_episodes: int = 1000
    """Start/goal pairs of the closed-loop evaluation."""
    eval_seed: int = 12345
    """Seed of the evaluation pairs (the project's)."""
    evals: int = 4
    """Closed-loop evaluations spread over each fit (the last at its end)."""
    seed: int = 0
    """Seed of the data and of the actors' initialisation."""

    def validate(self) -> "CapacityConfig":
        """Raise ``ValueError`` naming the bad field and what is allowed; return self."""
        positive = ("steps", "batch_size", "rollout_envs", "rollout_steps", "rollouts", "eval_episodes", "evals")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"--{name.replace('_', '-')}={value!r}; allowed: an integer >= 1")
        if self.evals > self.steps:
            raise ValueError(f"--evals={self.evals} is more than --steps={self.steps}; allowed: 1 .. steps")
        if not 0 < self.sample_fraction <= 1:
            raise ValueError(f"--sample-fraction={self.sample_fraction!r}; allowed: in (0, 1]")
        for name in ("lr", "gain", "damping"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"--{name}={value!r}; allowed: a finite number > 0")
        if not self.noise >= 0:
            raise ValueError(f"--noise={self.noise!r}; allowed: >= 0")
        if not self.hidden or any(not h or any(w < 1 for w in h) for h in self.hidden):
            raise ValueError(f"--hidden={self.hidden!r}; allowed: one or more comma-separated lists of widths >= 1, e.g. 256,256")
        return self


def reference_action(obs, dh, max_step, gain: float, damping: float):
    """The resolved-rate reference's normalised action for observations ``obs`` (..., 24)."""
    import jax.numpy as jnp

    from ddpg_jax import kinematics
    from ddpg_jax.envs import task

    q_slice, q_scale = task.obs_slice("q")
    e_slice, _ = task.obs_slice("tcp_pos_error")
    q = obs[..., q_slice] / q_scale
    e = obs[..., e_slice]
    jac = kinematics.geometric_jacobian(dh, q)[..., :3, :]
    jac_t = jnp.swapaxes(jac, -1, -2)
    gram = jac @ jac_t + damping**2 * jnp.eye(3, dtype=jac.dtype)
    dq = -(jac_t @ jnp.linalg.solve(gram, e[..., None]))[..., 0]
    return jnp.clip(gain * dq / max_step, -1.0, 1.0)


def joint_feature_fn(enabled: bool):
    """obs -> actor input: the observation, with sin and cos of the joint angles when enabled."""
    import jax.numpy as jnp

    from ddpg_jax.envs import task

    q_slice, q_scale = task.obs_slice("q")

    def features(obs):
        if not enabled:
            return obs
        q = obs[..., q_slice] / q_scale
        return jnp.concatenate([obs, jnp.sin(q), jnp.cos(q)], axis=-1)

    return features


def _envs(config: CapacityConfig):
    from ddpg_jax.envs import make_config, make_env

    path = Path(config.robot)
    name = str(path) if path.suffix == ".toml" else f"{config.robot}-reach"
    task_kw = {"task": "reach"} if path.suffix == ".toml" else {}
    train = make_env(name, backend="kinematic", config=make_config("reach", sample_fraction=config.sample_fraction), **task_kw)
    evaluation = make_env(
        name, backend="kinematic", autoreset=False,
        config=make_config("reach", sample_fraction=config.sample_fraction, terminate_on_success=False), **task_kw,
    )
    return train, evaluation


def collect(env, policy, config: CapacityConfig):
    """(obs, labels): states visited by the noisy reference on ``env`` and the reference's actions."""
    import jax
    import jax.numpy as jnp

    n, t = config.rollout_envs, config.rollout_steps

    @jax.jit
    def batch(key):
        k_reset, k_steps = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        noisy = (jnp.arange(n) % 2 == 1)[:, None]  # every other env explores

        def body(s, k):
            a = policy(s.obs)
            a_noisy = jnp.clip(a + config.noise * jax.random.normal(k, a.shape), -1.0, 1.0)
            return jax.vmap(env.step)(s, jnp.where(noisy, a_noisy, a)), s.obs

        _, obs = jax.lax.scan(body, state, jax.random.split(k_steps, t))
        obs = obs.reshape(-1, obs.shape[-1])
        return obs, policy(obs)

    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.rollouts)
    parts = [batch(k) for k in keys]
    return jnp.concatenate([p[0] for p in parts]), jnp.concatenate([p[1] for p in parts])


def fit(actor, obs, labels, evaluate, features, config: CapacityConfig) -> dict[str, Any]:
    """Regress ``actor`` (a :class:`ddpg_jax.networks.Actor`) on (obs, labels); ``evaluate(params)``
    (the closed-loop evaluator of that actor) at ``config.evals`` points of the fit."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from ddpg_jax import evaluation

    hidden = tuple(actor.hidden)
    k_init, k_fit = jax.random.split(jax.random.PRNGKey(config.seed + 1))
    params = actor.init(k_init, features(obs[:1]))
    optimiser = optax.adam(optax.cosine_decay_schedule(config.lr, config.steps))
    opt_state = optimiser.init(params)
    marks = sorted({round(config.steps * (i + 1) / config.evals) for i in range(config.evals)})

    def loss_fn(p, x, y):
        return jnp.mean((actor.apply(p, features(x)) - y) ** 2)

    @functools.partial(jax.jit, static_argnums=3)
    def run(params, opt_state, key, num):
        def body(carry, k):
            p, s = carry
            idx = jax.random.randint(k, (config.batch_size,), 0, obs.shape[0])
            loss, grads = jax.value_and_grad(loss_fn)(p, obs[idx], labels[idx])
            updates, s = optimiser.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), loss

        (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), jax.random.split(key, num))
        return params, opt_state, losses[-1]

    curve, done, t0 = [], 0, time.perf_counter()
    for mark in marks:
        k_fit, k = jax.random.split(k_fit)
        params, opt_state, loss = run(params, opt_state, k, mark - done)  # compiles once per segment length
        done = mark
        metrics = evaluation.summarize(evaluate(params))
        point = {"step": mark, "loss": float(loss), "fit_s": time.perf_counter() - t0, **{k: metrics[k] for k in SHOWN}}
        curve.append(point)
        print(f"  {'x'.join(map(str, hidden))}: step {mark:,} loss {point['loss']:.4f} success {point['success_rate']:.1%} "
              f"final_err {point['final_err']:.3f} m avg_err {point['avg_err']:.3f} m ({point['fit_s']:.0f} s)", flush=True)
    params_count = int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
    return {"hidden": list(hidden), "parameters": params_count, "curve": curve, **{k: curve[-1][k] for k in ("loss", *SHOWN)}}


def run(config: CapacityConfig) -> dict[str, Any]:
    """The reference's closed-loop metrics and one fit per actor size."""
    import jax

    from ddpg_jax import evaluation, networks
    from ddpg_jax.envs import task

    config.validate()
    env, eval_env = _envs(config)
    max_step = task.max_step(env.vel_max, env.config)

    def reference(obs):
        return reference_action(obs, env.dh, max_step, config.gain, config.damping)

    ref_eval = evaluation.make_jax_evaluator(eval_env, lambda _, obs: reference(obs), config.eval_episodes, config.eval_seed)
    ref = evaluation.summarize(ref_eval(None))
    print(f"reference (resolved rate, gain {config.gain}, damping {config.damping}): success {ref['success_rate']:.1%} "
          f"final_err {ref['final_err']:.3f} m avg_err {ref['avg_err']:.3f} m", flush=True)
    t0 = time.perf_counter()
    obs, labels = collect(env, reference, config)
    obs, labels = jax.block_until_ready((obs, labels))
    print(f"data: {obs.shape[0]:,} labelled states in {time.perf_counter() - t0:.0f} s", flush=True)
    features = joint_feature_fn(config.joint_features)
    fits = []
    for hidden in config.hidden:
        module = networks.Actor(action_size=labels.shape[-1], hidden=tuple(hidden))
        evaluate = evaluation.make_jax_evaluator(
            eval_env, lambda p, o, m=module: m.apply(p, features(o)), config.eval_episodes, config.eval_seed
        )
        fits.append(fit(module, obs, labels, evaluate, features, config))
    return {"reference": ref, "fits": fits, "states": int(obs.shape[0])}


def render(result: dict[str, Any], config: CapacityConfig) -> str:
    ref = result["reference"]
    rows = [{"actor": "reference (resolved rate)", "parameters": None, "loss": None, **{k: ref[k] for k in SHOWN}}]
    for f in result["fits"]:
        rows.append({"actor": "x".join(map(str, f["hidden"])) + (" + sin/cos q" if config.joint_features else ""),
                     "parameters": f["parameters"], "loss": f["loss"], **{k: f[k] for k in SHOWN}})
    return _common.markdown_table(rows, ["actor", "parameters", ("fit MSE", "loss"), ("success", "success_rate"),
                                         ("final_err [m]", "final_err"), ("avg_err [m]", "avg_err")])


def _widths(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of widths, e.g. 256,256") from None


def parse_args(argv: list[str] | None = None) -> tuple[CapacityConfig, argparse.Namespace]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    defaults = CapacityConfig()
    for field in dataclasses.fields(CapacityConfig):
        flag = "--" + field.name.replace("_", "-")
        value = getattr(defaults, field.name)
        if field.name == "hidden":
            p.add_argument(flag, type=_widths, nargs="+", default=list(value), metavar="W,W", help="actor widths, one list per actor")
        elif isinstance(value, bool):
            p.add_argument(flag, action="store_true", help="sin and cos of the joint angles as extra actor inputs")
        else:
            p.add_argument(flag, type=type(value), default=value, help=f"(default {value})")
    p.add_argument("--label", default="", help="suffix of the results file name")
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR)
    args = p.parse_args(argv)
    args.hidden = tuple(tuple(h) for h in args.hidden)
    return _common.config_from_args(p, CapacityConfig, args), args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    config, args = parse_args(argv)
    result = run(config)
    payload = {"config": dataclasses.asdict(config), **result}
    name = f"{NAME}-{_common.slugify(args.label)}" if args.label else NAME
    path = _common.save_results(name, payload, args.out_dir, info=_common.device_info())
    print(render(result, config))
    print(f"saved {path}")
    return {**payload, "path": str(path)}


if __name__ == "__main__":
    main()
    sys.exit(0)
