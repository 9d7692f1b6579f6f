"""How a reach ends: the precision probe of a trained policy and its critic.

On the evaluation's fixed start/goal pairs (exploration off, the whole horizon) the probe measures

* each episode's **end mode** over its last ``window`` steps: *parked* (the distance varies by less
  than ``park_range``), *cycling* (a limit cycle: turning points of the distance, with its amplitude
  and period), *drifting* (anything else: a steady approach or retreat), and its **reach history**:
  never reached the success radius, reached and left, inside at the end; with the TCP speed
  [mm/s], TCP displacement per step [mm] and joint step [rad] of those steps;
* the **actor against its critic** at the final states within ``near_radius`` of the goal: the
  actor's action, the critic's best of many sampled actions and a damped-least-squares IK step that
  would close the error, each scored by the critic and by the distance one ideal servo step would
  leave; then ``continue_steps`` more control steps of each (the actor, the critic's greedy choice,
  IK) from those states on the probe's physics;
* the **critic's value of being closer**: Q at those states with the observed position error
  scaled by ``error_scales`` (0 = at the goal), against Q as observed;
* the **kinematic model's step against the simulated one** along the actor's episodes, by distance band:
  how far the TCP the ideal servo step predicts (the action rule's target through the kinematics, the
  learner's kinematic terms) lies from where the physics took it in one control step (fixed goals);
* **counterfactual policies** (no retraining): the actor's action scaled, cubed or ramped near the
  goal, and IK inside the success radius, each over the whole evaluation.

``benchmarks/precision_probe.py`` runs it on a run directory or a sweep's saved runs and writes
the JSON and PNG.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax.core import checks
from ddpg_jax.envs import task
from ddpg_jax.evaluate.evaluation import eval_set
from ddpg_jax.model import kinematics


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """The probe's settings."""

    episodes: int = 1000
    """Start/goal pairs (the evaluation's, drawn with ``seed``)."""
    seed: int = 12345
    """Seed of the pairs (the trainer's ``eval_seed``)."""
    window: int = 30
    """Last control steps whose motion classifies an episode's end."""
    park_range: float = 0.001
    """An end whose distance varies by less than this over ``window`` steps is parked [m]."""
    cycle_band: float = 2e-4
    """Hysteresis of the distance's turning points [m] (smaller wiggles are not turns)."""
    cycle_turns: int = 3
    """An end with at least this many turning points of the distance (and not parked) is a limit cycle."""
    near_radius: float = 0.05
    """Final states within this distance of the goal are probed [m]."""
    samples: int = 512
    """Actions the critic scores per probed state (a quarter uniform, the rest about the actor's action)."""
    sample_spreads: tuple[float, ...] = (0.03, 0.1, 0.3)
    """Std of the Gaussian samples about the actor's action (one group each)."""
    continue_steps: int = 30
    """Control steps each policy runs on from the probed states."""
    error_scales: tuple[float, ...] = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0)
    """Factors on the observed position error for the critic's value of being closer."""
    near_goal: float = 0.03
    """The counterfactuals change the actor's action within this distance [m]."""
    ik_damping: float = 0.01
    """Damping of the IK step [m]."""

    def validate(self) -> "ProbeConfig":
        counts = ("episodes", "window", "cycle_turns", "samples", "continue_steps")
        sizes = ("park_range", "cycle_band", "near_radius", "near_goal", "ik_damping")
        return checks.check(
            self,
            [(name, checks.is_int(getattr(self, name)) and getattr(self, name) >= 1, "a positive integer") for name in counts]
            + [(name, lambda name=name: getattr(self, name) > 0, "a positive number") for name in sizes]
            + [("samples", lambda: self.samples >= 4, "at least 4")],
            "{field}={value!r} is not allowed: {allowed}",
        )


# ------------------------------------------------------------------------------- end modes
def _turning_points(d: np.ndarray, band: float) -> int:
    """Turning points of the series ``d``: reversals by more than ``band`` from the last extreme."""
    turns, direction = 0, 0
    hi = lo = d[0]
    for x in d[1:]:
        if direction == 0:
            if x > lo + band:
                direction, hi = 1, x
            elif x < hi - band:
                direction, lo = -1, x
            hi, lo = max(hi, x), min(lo, x)
        elif direction > 0:
            if x > hi:
                hi = x
            elif x < hi - band:
                turns, direction, lo = turns + 1, -1, x
        else:
            if x < lo:
                lo = x
            elif x > lo + band:
                turns, direction, hi = turns + 1, 1, x
    return turns


def end_modes(dist: np.ndarray, tcp_pos: np.ndarray, q: np.ndarray, success_radius: float, control_dt: float, config: ProbeConfig) -> dict:
    """Per episode, from the per-step distance (N, T), TCP position (N, T, 3) and joints (N, T, 6):
    ``mode`` (parked / cycling / drifting), ``history`` (never / left / inside), the last window's
    distance range, net change, turning points, cycle amplitude [m] and period [steps], and its
    median TCP speed [m/s], TCP step [m] and joint step [rad]."""
    w = min(config.window, dist.shape[1] - 1)
    tail = dist[:, -w - 1 :]
    rng = tail.max(axis=1) - tail.min(axis=1)
    net = tail[:, -1] - tail[:, 0]
    turns = np.array([_turning_points(x, config.cycle_band) for x in tail])
    step_m = np.linalg.norm(np.diff(tcp_pos[:, -w - 1 :], axis=1), axis=-1)
    joint_step = np.linalg.norm(np.diff(q[:, -w - 1 :], axis=1), axis=-1)
    parked = rng < config.park_range
    cycling = ~parked & (turns >= config.cycle_turns)
    mode = np.where(parked, "parked", np.where(cycling, "cycling", "drifting"))
    inside = dist < success_radius
    reached = inside.any(axis=1)
    final_in = inside[:, -1]
    history = np.where(final_in, "inside", np.where(reached, "left", "never"))
    return {
        "mode": mode,
        "history": history,
        "final_err": dist[:, -1],
        "range": rng,
        "net": net,
        "turns": turns,
        "cycle_amplitude": np.where(cycling, rng / 2.0, 0.0),
        "cycle_period": np.where(cycling, 2.0 * w / np.maximum(turns, 1), 0.0),
        "tcp_step": np.median(step_m, axis=1),
        "tcp_speed": np.median(step_m, axis=1) / control_dt,
        "joint_step": np.median(joint_step, axis=1),
    }


def summarize_modes(modes: dict, success_radius: float) -> dict:
    """Counts and figures of :func:`end_modes`: overall, and for the misses (final error >= the radius)."""

    def stats(mask):
        n = int(mask.sum())
        out = {"episodes": n, "fraction": float(mask.mean()) if mask.size else 0.0}
        if n:
            out.update(
                final_err_median_mm=float(np.median(modes["final_err"][mask]) * 1e3),
                range_median_mm=float(np.median(modes["range"][mask]) * 1e3),
                tcp_speed_median_mm_s=float(np.median(modes["tcp_speed"][mask]) * 1e3),
                tcp_step_median_mm=float(np.median(modes["tcp_step"][mask]) * 1e3),
                joint_step_median_rad=float(np.median(modes["joint_step"][mask])),
            )
        return out

    miss = modes["final_err"] >= success_radius
    out: dict[str, Any] = {"all": stats(np.ones_like(miss)), "misses": stats(miss)}
    for mode in ("parked", "cycling", "drifting"):
        out[mode] = stats(modes["mode"] == mode)
        out[f"misses_{mode}"] = stats(miss & (modes["mode"] == mode))
    for h in ("never", "left", "inside"):
        out[f"history_{h}"] = stats(modes["history"] == h)
    cyc = modes["mode"] == "cycling"
    if cyc.any():
        out["cycling"]["amplitude_median_mm"] = float(np.median(modes["cycle_amplitude"][cyc]) * 1e3)
        out["cycling"]["period_median_steps"] = float(np.median(modes["cycle_period"][cyc]))
    band = (modes["final_err"] >= 0.005) & (modes["final_err"] < 0.04)
    out["ends_5_to_40_mm"] = {**stats(band), "parked_fraction": float((modes["mode"][band] == "parked").mean()) if band.any() else 0.0}
    return out


# ------------------------------------------------------------------------------- the probe
class PrecisionProbe:
    """The probe's jitted pieces, compiled once for any number of trained policies of one network
    layout: ``actor(nets, obs) -> action`` and ``q(nets, obs, action) -> (batch,)`` (the smaller of
    the critics), where ``nets`` is a pytree of one run's parameters whose ``"exponent"`` is its
    ``action_exponent``; ``env``: the evaluation env (a :class:`~ddpg_jax.envs.reach.ReachEnv` with
    ``terminate_on_success=False``, no auto-reset)."""

    def __init__(self, env, actor: Callable, q: Callable, config: ProbeConfig = ProbeConfig()):
        if env.config.terminate_on_success or env.autoreset:
            raise ValueError("the probe needs an env with terminate_on_success=False and autoreset=False")
        self.env, self.actor, self.q, self.config = env, actor, q, config.validate()
        self.cfg = env.config
        self.max_step = task.max_step(env.vel_max, env.config)
        horizon, onward = env.config.horizon, self.config.continue_steps
        self.start = jax.jit(self._start)
        self.whole = jax.jit(lambda nets, s, k: self.rollout_kind(nets, s, k, horizon))
        self.onward = jax.jit(lambda nets, s, k: self.rollout_kind(nets, s, k, onward))
        self.compare = jax.jit(self._compare)

    def _rule(self, nets):
        return dataclasses.replace(self.cfg, action_exponent=nets["exponent"])

    # ---------------------------------------------------------------- policies
    def ik_action(self, nets, q, goal_pos):
        """A damped-least-squares step towards ``goal_pos`` as an action (direction kept when clipped)."""
        tcp, _ = kinematics.tcp_pose(self.env.dh, q)
        jac = kinematics.geometric_jacobian(self.env.dh, q)[:3]
        lam = self.config.ik_damping
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + lam**2 * jnp.eye(3), goal_pos - tcp)
        lin = dq / self.max_step
        lin = lin / jnp.maximum(1.0, jnp.max(jnp.abs(lin)))
        return jnp.sign(lin) * jnp.abs(lin) ** (1.0 / nets["exponent"])

    def critic_best(self, nets, obs, a_pi, key):
        """The best of ``samples`` actions by the critic: a quarter uniform in [-1, 1], the rest Gaussian
        about ``a_pi`` at each of ``sample_spreads``; the actor's own action is a candidate too."""
        n = self.config.samples
        spreads = self.config.sample_spreads
        per = (n - n // 4) // len(spreads)
        k_u, k_g = jax.random.split(key)
        uniform = jax.random.uniform(k_u, (n // 4, task.ACTION_SIZE), jnp.float32, -1.0, 1.0)
        gauss = [a_pi + s * jax.random.normal(k, (per, task.ACTION_SIZE)) for s, k in zip(spreads, jax.random.split(k_g, len(spreads)))]
        cands = jnp.clip(jnp.concatenate([a_pi[None], uniform, *gauss]), -1.0, 1.0)
        values = self.q(nets, jnp.broadcast_to(obs, (cands.shape[0], obs.shape[0])), cands)
        return cands[jnp.argmax(values)], jnp.max(values)

    def servo_step(self, nets, q, action):
        """The joints one ideal servo step of ``action`` reaches from ``q``."""
        return task.servo_target(q, action, self.env.q_min, self.env.q_max, self.env.vel_max, self._rule(nets), jnp)

    # ---------------------------------------------------------------- episodes
    def rollout(self, nets, states, steps: int, choose: Callable):
        """``steps`` control steps of ``choose(nets, state, key) -> action`` per env from ``states``;
        per step (steps, N): dist, TCP position, joints, action; and for :func:`model_step_error` the
        distance before the step, the TCP the ideal servo step predicts (the action rule's target through
        the kinematics), and the joint velocities after the step, simulated and ideal."""
        env = self.env
        weights = {"action_exponent": nets["exponent"]}

        def body(carry, key):
            s = carry
            keys = jax.random.split(key, s.obs.shape[0])
            action = jnp.clip(jax.vmap(lambda si, ki: choose(nets, si, ki))(s, keys), -1.0, 1.0)
            q0, _ = env.physics.joints(s.physics)
            before = jnp.linalg.norm(s.info["achieved"] - s.task.goal_pos, axis=-1)
            target = jax.vmap(lambda x, a: self.servo_step(nets, x, a))(q0, action)
            predicted = kinematics.tcp_pose(env.dh, target)[0]
            s = jax.vmap(lambda si, ai: env.step(si, ai, weights))(s, action)
            q, qdot = env.physics.joints(s.physics)
            ideal_qdot = (target - q0) / self.cfg.control_dt
            return s, (s.metrics["dist"], s.info["achieved"], q, action, before, predicted, qdot, ideal_qdot)

        keys = jax.random.split(jax.random.PRNGKey(1), steps)
        final, (dist, pos, q, act, before, predicted, qdot, ideal_qdot) = jax.lax.scan(body, states, keys)
        return final, {
            "dist": dist,
            "tcp_pos": pos,
            "q": q,
            "action": act,
            "dist_before": before,
            "predicted_tcp": predicted,
            "qdot": qdot,
            "ideal_qdot": ideal_qdot,
        }

    def rollout_kind(self, nets, states, kind, steps: int):
        """:meth:`rollout` of the policy ``KINDS[kind]`` (``kind`` traced: one compiled program
        serves every policy of the probe)."""
        branches = [self.policy_chooser(k) for k in KINDS]
        return self.rollout(nets, states, steps, lambda n, s, key: jax.lax.switch(kind, branches, n, s, key))

    def _start(self):
        """The evaluation's initial states."""
        keys, q0, goal_q = eval_set(self.env, self.config.episodes, self.config.seed)
        return jax.vmap(self.env.reset_to)(keys, q0, goal_q)

    def policy_chooser(self, kind: str) -> Callable:
        """The policy ``choose(nets, state, key)`` of a kind: ``actor``, ``scaled`` (x0.3 within
        ``near_goal``), ``cubed`` (a^3 within it), ``ramped`` (x min(1, dist / near_goal)),
        ``ik_inside`` (IK within the success radius), ``ik`` (IK everywhere), ``critic`` (the
        critic's best sampled action)."""
        if kind not in KINDS:
            raise ValueError(f"kind={kind!r}; allowed: {', '.join(KINDS)}")
        near, radius = self.config.near_goal, self.cfg.success_radius

        def choose(nets, s, key):
            a = self.actor(nets, s.obs)
            dist = jnp.linalg.norm(s.info["achieved"] - s.task.goal_pos)
            q, _ = self.env.physics.joints(s.physics)
            if kind == "actor":
                return a
            if kind == "scaled":
                return jnp.where(dist < near, 0.3 * a, a)
            if kind == "cubed":
                return jnp.where(dist < near, a**3, a)
            if kind == "ramped":
                return a * jnp.minimum(1.0, dist / near)
            if kind == "ik_inside":
                return jnp.where(dist < radius, self.ik_action(nets, q, s.task.goal_pos), a)
            if kind == "ik":
                return self.ik_action(nets, q, s.task.goal_pos)
            return self.critic_best(nets, s.obs, a, key)[0]

        return choose

    def _compare(self, nets, s, key):
        """At states ``s``: the actor's action, the critic's best sampled one and the IK step, each
        with its Q, the distance one ideal servo step leaves and the cosine of that step's TCP motion
        with the direction to the goal; and Q with the observed position error scaled."""
        env, cfg = self.env, self.config
        obs, goal = s.obs, s.task.goal_pos
        qj, _ = env.physics.joints(s.physics)
        a_pi = jax.vmap(lambda o: self.actor(nets, o))(obs)
        a_q, q_best = jax.vmap(lambda o, a, k: self.critic_best(nets, o, a, k))(obs, a_pi, jax.random.split(key, obs.shape[0]))
        a_ik = jax.vmap(lambda x, g: self.ik_action(nets, x, g))(qj, goal)
        tcp = jax.vmap(lambda x: kinematics.tcp_pose(env.dh, x)[0])(qj)
        to_goal = goal - tcp
        out = {"dist": jnp.linalg.norm(to_goal, axis=-1), "q_critic_best": q_best}
        for who, a in (("actor", a_pi), ("critic", a_q), ("ik", a_ik)):
            moved = jax.vmap(lambda x, y: kinematics.tcp_pose(env.dh, self.servo_step(nets, x, y))[0])(qj, a) - tcp
            out[f"q_{who}"] = self.q(nets, obs, a)
            out[f"dist1_{who}"] = jnp.linalg.norm(to_goal - moved, axis=-1)
            norms = jnp.linalg.norm(moved, axis=-1) * out["dist"]
            out[f"cos_{who}"] = jnp.sum(moved * to_goal, -1) / jnp.maximum(norms, 1e-12)
            out[f"norm_{who}"] = jnp.linalg.norm(a, axis=-1)
        pos, _ = task.obs_slice("tcp_pos_error")
        scaled = []
        for lam in cfg.error_scales:
            o = obs.at[:, pos].multiply(lam)
            scaled.append(self.q(nets, o, jax.vmap(lambda x: self.actor(nets, x))(o)))
        out["q_scaled"] = jnp.stack(scaled, axis=-1)
        return out


KINDS = ("actor", "scaled", "cubed", "ramped", "ik_inside", "ik", "critic")
"""Every policy of the probe (``PrecisionProbe.policy_chooser``)."""
COUNTERFACTUALS = ("actor", "scaled", "cubed", "ramped", "ik_inside")
"""The whole-evaluation policies of the probe."""
CONTINUATIONS = ("actor", "critic", "ik")
"""The policies that run on from the probed near-goal states."""


MODEL_BANDS_M = (0.0, 0.005, 0.02, 0.05, 0.2, np.inf)
"""Distance bands [m] (before the step) of :func:`model_step_error`."""


def model_step_error(rec: dict, tcp_start: np.ndarray, goal: np.ndarray) -> dict:
    """How far the ideal servo step (the kinematic model of ``ddpg_jax.learn.kinematic``) is from the
    simulated one, per band of the distance to the goal before the step, from a :meth:`PrecisionProbe.rollout`
    record (arrays (T, N, ...)), the TCP before the first step (N, 3) and the goals (N, 3): per band the steps,
    the median and p90 of the TCP gap between prediction and simulation [mm], the median gap in the
    distance to the goal [mm], the median share of the predicted TCP motion that the simulated step covers,
    and the median ratio of simulated to ideal joint speed (|qdot| / |(q' - q) / dt|)."""
    tcp_after = np.asarray(rec["tcp_pos"])
    tcp_before = np.concatenate([np.asarray(tcp_start)[None], tcp_after[:-1]], axis=0)
    predicted = np.asarray(rec["predicted_tcp"])
    before = np.asarray(rec["dist_before"])
    gap = np.linalg.norm(predicted - tcp_after, axis=-1)
    dist_gap = np.abs(np.linalg.norm(predicted - goal[None], axis=-1) - np.asarray(rec["dist"]))
    moved_pred = np.linalg.norm(predicted - tcp_before, axis=-1)
    moved_sim = np.linalg.norm(tcp_after - tcp_before, axis=-1)
    speed_ratio = np.linalg.norm(np.asarray(rec["qdot"]), axis=-1) / np.maximum(
        np.linalg.norm(np.asarray(rec["ideal_qdot"]), axis=-1), 1e-9
    )
    bands = []
    for lo, hi in zip(MODEL_BANDS_M[:-1], MODEL_BANDS_M[1:]):
        m = (before >= lo) & (before < hi)
        moving = m & (moved_pred > 1e-6)
        row = {"band_mm": [lo * 1e3, hi * 1e3 if np.isfinite(hi) else None], "steps": int(m.sum())}
        if m.any():
            row.update(
                tcp_gap_median_mm=float(np.median(gap[m]) * 1e3),
                tcp_gap_p90_mm=float(np.percentile(gap[m], 90) * 1e3),
                dist_gap_median_mm=float(np.median(dist_gap[m]) * 1e3),
                predicted_step_median_mm=float(np.median(moved_pred[m]) * 1e3),
            )
        if moving.any():
            row.update(
                covered_share_median=float(np.median(moved_sim[moving] / moved_pred[moving])),
                joint_speed_ratio_median=float(np.median(speed_ratio[moving])),
            )
        bands.append(row)
    return {"bands": bands}


def _pad_to(idx: np.ndarray, n: int) -> np.ndarray:
    """``idx`` repeated cyclically to length ``n`` (fixed shapes: one compiled program for any count)."""
    return np.resize(idx, n)


def run_probe(probe: PrecisionProbe, nets, log=print) -> dict:
    """The whole probe of one run's ``nets``: end modes, actor against critic near the goal, the
    critic's value of being closer, continuations and counterfactuals. Returns a JSON-ready dict
    (with ``arrays`` for :func:`plot_probe`)."""
    cfg, env = probe.config, probe.env
    radius = env.config.success_radius
    states = probe.start()
    results: dict[str, Any] = {"config": dataclasses.asdict(cfg)}
    final = None
    for kind in COUNTERFACTUALS:
        end, rec = probe.whole(nets, states, KINDS.index(kind))
        rec = jax.device_get(rec)
        dist = np.asarray(rec["dist"]).T
        final_err = dist[:, -1]
        results.setdefault("counterfactuals", {})[kind] = {
            "success_rate": float(np.mean(final_err < radius)),
            "success_rate_1cm": float(np.mean(final_err < 0.01)),
            "final_err_median_mm": float(np.median(final_err) * 1e3),
            "final_err_p90_mm": float(np.percentile(final_err, 90) * 1e3),
        }
        log(f"  {kind:>10}: success {np.mean(final_err < radius):.1%}, median final error {np.median(final_err) * 1e3:.1f} mm")
        if kind == "actor":
            final = end
            results["model_step"] = model_step_error(rec, np.asarray(states.info["achieved"]), np.asarray(states.task.goal_pos))
            for band in results["model_step"]["bands"]:
                if band["steps"]:
                    lo, hi = band["band_mm"]
                    log(
                        f"  model step, {lo:g}-{hi if hi is not None else 'inf'} mm: TCP gap median {band['tcp_gap_median_mm']:.2f} mm "
                        f"(p90 {band['tcp_gap_p90_mm']:.2f}), covered {band.get('covered_share_median', float('nan')):.2f} of the predicted motion"
                    )
            modes = end_modes(dist, np.swapaxes(rec["tcp_pos"], 0, 1), np.swapaxes(rec["q"], 0, 1), radius, env.config.control_dt, cfg)
            results["end_modes"] = summarize_modes(modes, radius)
            action = np.swapaxes(rec["action"], 0, 1)
            tail = action[:, -cfg.window :]
            results["end_actions"] = {
                "action_norm_median": float(np.median(np.linalg.norm(tail, axis=-1))),
                "jitter_action_units": float(np.mean(np.sum(np.abs(np.diff(action, axis=1)), axis=-1))),
                "jitter_last_window_action_units": float(np.mean(np.sum(np.abs(np.diff(tail, axis=1)), axis=-1))),
                "jitter_per_joint": [float(x) for x in np.mean(np.abs(np.diff(action, axis=1)), axis=(0, 1))],
                "action_abs_mean_per_joint_last_window": [float(x) for x in np.mean(np.abs(tail), axis=(0, 1))],
            }
            results["arrays"] = {"dist": dist, "modes": modes}

    # ---- actor against critic at the final states near the goal (padded to a fixed count)
    final_dist = results["arrays"]["dist"][:, -1]
    near = np.flatnonzero(final_dist < cfg.near_radius)
    results["near"] = {"states": int(near.size), "radius_m": cfg.near_radius}
    if near.size == 0:
        return results
    idx = _pad_to(near, cfg.episodes)
    sub = jax.tree.map(lambda x: x[idx], final)
    c = jax.device_get(probe.compare(nets, sub, jax.random.PRNGKey(2)))
    c = {k: np.asarray(v)[: near.size] for k, v in c.items()}
    d0 = np.maximum(c["dist"], 1e-9)
    unit = {}
    for who in ("actor", "critic", "ik"):
        unit[who] = {
            "one_step_ratio_median": float(np.median(c[f"dist1_{who}"] / d0)),
            "one_step_dist_median_mm": float(np.median(c[f"dist1_{who}"]) * 1e3),
            "cosine_to_goal_median": float(np.median(c[f"cos_{who}"])),
            "action_norm_median": float(np.median(c[f"norm_{who}"])),
        }
    results["near"].update(
        dist_median_mm=float(np.median(c["dist"]) * 1e3),
        one_step=unit,
        q_critic_best_minus_actor_median=float(np.median(c["q_critic_best"] - c["q_actor"])),
        q_ik_minus_actor_median=float(np.median(c["q_ik"] - c["q_actor"])),
        q_ik_above_actor_fraction=float(np.mean(c["q_ik"] > c["q_actor"])),
        q_actor_median=float(np.median(c["q_actor"])),
    )
    if 1.0 in cfg.error_scales:
        i_one = cfg.error_scales.index(1.0)
        rel = c["q_scaled"] - c["q_scaled"][:, i_one : i_one + 1]
        results["near"]["q_by_error_scale"] = {
            "scales": list(cfg.error_scales),
            "minus_observed_median": [float(x) for x in np.median(rel, axis=0)],
            "closer_preferred_fraction": float(np.mean(c["q_scaled"][:, 0] > c["q_scaled"][:, i_one])),
        }
    results["arrays"]["near"] = c

    # ---- continuations from the probed states
    cont = {}
    for kind in CONTINUATIONS:
        _, rec = probe.onward(nets, sub, KINDS.index(kind))
        d = np.asarray(jax.device_get(rec["dist"])).T[: near.size, -1]
        cont[kind] = {
            "final_err_median_mm": float(np.median(d) * 1e3),
            "within_radius": float(np.mean(d < radius)),
            "within_5mm": float(np.mean(d < 0.005)),
            "within_1mm": float(np.mean(d < 0.001)),
        }
        log(f"  continue {kind:>6} {cfg.continue_steps} steps: median {np.median(d) * 1e3:.2f} mm, within 5 mm {np.mean(d < 0.005):.1%}")
    results["near"]["continue"] = {"steps": cfg.continue_steps, "from_median_mm": float(np.median(c["dist"]) * 1e3), **cont}
    return results


def plot_probe(results: dict, path, title: str = "") -> None:
    """Four panels: final errors by end mode, one-step distance ratio by policy, Q against the error
    scale, and the counterfactuals' success."""
    import matplotlib  # only where the probe is plotted (~0.5 s to import); the Agg backend set before pyplot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after matplotlib.use

    arrays = results.get("arrays", {})
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2))
    modes = arrays.get("modes")
    if modes is not None:
        bins = np.logspace(-4, 0, 41)
        for mode in ("parked", "cycling", "drifting"):
            m = modes["mode"] == mode
            axes[0].hist(np.maximum(modes["final_err"][m], 1e-4), bins=bins, alpha=0.6, label=f"{mode} ({m.mean():.0%})")
        axes[0].set_xscale("log")
        axes[0].axvline(0.02, color="k", ls="--", lw=1)
        axes[0].set_xlabel("final distance [m]")
        axes[0].set_ylabel("episodes")
        axes[0].legend(fontsize=8)
        axes[0].set_title("end mode (last steps)")
    near = arrays.get("near")
    if near is not None:
        d0 = np.maximum(near["dist"], 1e-9)
        for who in ("actor", "critic", "ik"):
            axes[1].scatter(d0 * 1e3, near[f"dist1_{who}"] / d0, s=4, alpha=0.5, label=who)
        axes[1].set_xlabel("distance at the probed state [mm]")
        axes[1].set_ylabel("distance after one ideal step / before")
        axes[1].set_yscale("log")
        axes[1].legend(fontsize=8)
        axes[1].set_title("one step of each policy")
        qs = results["near"].get("q_by_error_scale")
        if qs:
            axes[2].plot(qs["scales"], qs["minus_observed_median"], marker="o")
            axes[2].axhline(0, color="k", lw=0.5)
            axes[2].set_xlabel("factor on the observed position error (0 = at the goal)")
            axes[2].set_ylabel("median Q - Q(observed)")
            axes[2].set_title("does the critic prefer closer?")
    cf = results.get("counterfactuals", {})
    if cf:
        names = list(cf)
        axes[3].bar(names, [cf[n]["success_rate"] for n in names])
        axes[3].set_ylim(0, 1)
        axes[3].set_ylabel("success at the radius")
        axes[3].set_title("counterfactual policies")
        axes[3].tick_params(axis="x", rotation=30)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
