"""The arm's physics options side by side: one control step's cost on the same envs, and its joints against C MuJoCo's.

    python benchmarks/physics_speed.py                                   # GPU: 1,024 and 8,192 envs, every option
    python benchmarks/physics_speed.py --num-envs 8 64 --steps 5 --check-steps 100   # CPU (its figures only indicate)
    python benchmarks/physics_speed.py --options mjx:full mjx:no_limits rigid        # some options only

Options (``--options``; default: all, the Warp ones where ``warp-lang`` imports, else recorded as skipped):

* ``mjx:<variant>``: the MJX backend with ``ReachConfig(mjx_physics=<variant>)``: ``full`` (today's model),
  ``no_limits`` (no joint-limit constraint rows, so no constraint solver), ``lean`` (no_limits without gravity
  and its compensation, springs and dampers); ``ddpg_jax.envs.reach.MJX_DISABLED`` has the flags;
* ``mjx:full+iterations=K``: the full model with the constraint solver's iteration limit set to K (MuJoCo's
  ``<option iterations>``; not a config option: what a cap would save);
* ``warp:<variant>``: the same models on MJX's Warp implementation (``ReachConfig(mjx_physics="warp:<variant>")``);
* ``rigid``: the rigid-body twin (``ddpg_jax/envs/rigid.py``), the reference of what a fused step costs.

For each option and size one program: ``lax.scan`` over ``--steps`` control steps of the vmapped envs (the
action rule, ``decimation`` physics substeps), the actions an input array (uniform in [-1, 1]; the first lanes
carry the check streams), returning the check lanes' joints per step. The programs are lowered one after
another and compiled at once (``ddpg_jax.core.utils.compile_concurrently``), then timed one at a time (a warm-up
call, then the median of ``--repeats``): ms per control step (all envs), control steps/s, the speed-up over
``mjx:full`` at the same size.

The joint check runs the first size's program for ``--check-steps`` control steps (chained calls) on the check
lanes, four streams of ``--check-lanes`` each: ``within`` (smooth actions from the central half of each joint's
range: no limit is reached), ``saturating`` (uniform random actions from there: servos at their effort limits),
``limits`` (smooth actions from anywhere in the range, as training draws starts: some joints reach a limit) and
``push`` (actions held at +1 or -1: joints driven against their limits). Per option and stream: the largest
|q - q_ref| over the steps [rad] against C MuJoCo (float64, the generated model as it is; MJX parts from it
where a servo saturates, docs/task.md) and against ``mjx:full``, and C MuJoCo's share of substeps with a limit
row active. Saves ``<out-dir>/physics_speed-<device>.json`` and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import Any

try:  # imported as benchmarks.physics_speed (tests) or run as a script from benchmarks/
    from benchmarks import _common
except ImportError:  # pragma: no cover - script mode
    import _common

DEFAULT_NUM_ENVS = (1024, 8192)
STREAMS = ("within", "saturating", "limits", "push")
MJX_OPTIONS = ("mjx:full", "mjx:no_limits", "mjx:lean", "mjx:full+iterations=3")
WARP_OPTIONS = ("warp:full", "warp:no_limits")
DEFAULT_OPTIONS = MJX_OPTIONS + WARP_OPTIONS + ("rigid",)


def parse_option(spec: str) -> dict[str, Any]:
    """``"mjx:full+iterations=3"`` -> ``{"backend": "mjx", "impl": "jax", "variant": "full", "iterations": 3}``."""
    from ddpg_jax.envs.task import MJX_VARIANTS

    if spec == "rigid":
        return {"backend": "rigid"}
    head, _, extra = spec.partition("+")
    impl, colon, variant = head.partition(":")
    if not colon or impl not in ("mjx", "warp") or variant not in MJX_VARIANTS:
        raise ValueError(f"option {spec!r}: use rigid, mjx:<variant> or warp:<variant> with a variant of {list(MJX_VARIANTS)}")
    out: dict[str, Any] = {"backend": "mjx", "impl": "jax" if impl == "mjx" else "warp", "variant": variant}
    if extra:
        key, eq, value = extra.partition("=")
        if key != "iterations" or not eq or not value.isdigit() or int(value) < 1:
            raise ValueError(f"option {spec!r}: the only setting after '+' is iterations=K (an integer >= 1)")
        out["iterations"] = int(value)
    return out


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="ur5e", help="ur5e, aubo_i5 or a D-H table (.toml)")
    p.add_argument("--num-envs", type=int, nargs="+", default=list(DEFAULT_NUM_ENVS))
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per program (median)")
    p.add_argument("--check-steps", type=int, default=300, help="control steps of the joint check (rounded up to whole calls)")
    p.add_argument("--check-lanes", type=int, default=8, help="envs per check stream (at most a quarter of the first size)")
    p.add_argument("--options", nargs="+", default=list(DEFAULT_OPTIONS), help="physics options (module doc)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", action="store_true", help="the persistent compilation cache (compile_s then measures its loads)")
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR)
    args = p.parse_args(argv)
    if min(args.num_envs) < 1 or args.steps < 1 or args.repeats < 1 or args.check_steps < 0 or args.check_lanes < 1:
        p.error("--num-envs, --steps, --repeats and --check-lanes must be >= 1, --check-steps >= 0")
    for spec in args.options:
        try:
            parse_option(spec)
        except ValueError as err:
            p.error(str(err))
    return args


# ------------------------------------------------------------------------------------ the physics of an option
@dataclasses.dataclass
class Physics:
    """One option's ``init(q0)``, ``step(state, ctrl)`` and ``joints(state)`` (unbatched), or why it cannot run."""

    option: str
    physics: Any = None
    skipped: str | None = None


def build(spec: str, robot) -> Physics:
    from ddpg_jax.core import utils
    from ddpg_jax.envs import reach
    from ddpg_jax.envs.task import ReachConfig

    o = parse_option(spec)
    if o["backend"] == "rigid":
        return Physics(spec, reach.RigidPhysics(robot, ReachConfig()))
    if o["impl"] == "warp" and not reach.warp_available():
        return Physics(spec, skipped="warp-lang is not installed (pip install warp-lang; MuJoCo Warp runs fast on an NVIDIA GPU)")
    physics = reach.MJXPhysics(robot, ReachConfig(mjx_physics=o["variant"] if o["impl"] == "jax" else f"warp:{o['variant']}"))
    if "iterations" in o:  # the solver's cap, on the model MJX steps
        physics.mj_model.opt.iterations = o["iterations"]
        physics.model = utils.quiet_mjx_import().put_model(physics.mj_model, **({"impl": "warp"} if o["impl"] == "warp" else {}))
    return Physics(spec, physics)


def rollout_fn(physics, control, steps: int, check: int):
    """Jitted ``(state, actions (steps, n, 6)) -> (state, q of the first ``check`` lanes (steps, check, 6))``."""
    import jax
    import jax.numpy as jnp

    def one(s, a):
        q, _ = physics.joints(s)
        return physics.step(s, control(q, a), jnp.zeros((), jnp.float32))

    step = jax.vmap(one)

    def rollout(state, actions):
        def body(s, a):
            s = step(s, a)
            return s, physics.joints(s)[0][:check]

        return jax.lax.scan(body, state, actions, length=steps)

    return jax.jit(rollout)


# ------------------------------------------------------------------------------------ the check streams
def check_streams(robot, lanes: int, steps: int, seed: int):
    """(q0 (4 lanes, 6), actions (steps, 4 lanes, 6)) of :data:`STREAMS`, ``lanes`` each, float32."""
    import numpy as np

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    mid, quarter = (lo + hi) / 2, (hi - lo) / 4
    t = np.arange(steps)[:, None, None]
    smooth = lambda: 0.6 * np.sin(0.05 * t + rng.uniform(0, 2 * np.pi, (1, lanes, 6)))  # noqa: E731
    q0 = [rng.uniform(mid - quarter, mid + quarter, (lanes, 6)), rng.uniform(mid - quarter, mid + quarter, (lanes, 6))]
    q0 += [rng.uniform(lo, hi, (lanes, 6)), rng.uniform(lo, hi, (lanes, 6))]
    acts = [
        smooth(),
        rng.uniform(-1, 1, (steps, lanes, 6)),
        smooth(),
        np.broadcast_to(rng.choice([-1.0, 1.0], (1, lanes, 6)), (steps, lanes, 6)),
    ]
    return np.concatenate(q0).astype(np.float32), np.concatenate(acts, axis=1).astype(np.float32)


def c_mujoco(robot, q0, actions):
    """C MuJoCo's joints (steps, lanes, 6) under the env's action rule, and its share of substeps with a constraint row per lane."""
    import mujoco
    import numpy as np

    from ddpg_jax.envs import task
    from ddpg_jax.envs.task import ReachConfig
    from ddpg_jax.model import mjcf

    cfg = ReachConfig()
    m = mjcf.load_model(robot, timestep=cfg.physics_dt, actuator="position")
    d = mujoco.MjData(m)
    lo, hi, vel = (np.asarray(x, np.float64) for x in (robot.q_min, robot.q_max, robot.vel_max))
    out = np.zeros(actions.shape)
    active = np.zeros(q0.shape[0])
    for i in range(q0.shape[0]):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = d.ctrl[:] = q0[i]
        for k in range(actions.shape[0]):
            d.ctrl[:] = task.servo_target(d.qpos, actions[k, i], lo, hi, vel, cfg, np)
            for _ in range(cfg.decimation):
                mujoco.mj_step(m, d)
                active[i] += d.nefc > 0
            out[k, i] = d.qpos
    return out, active / (actions.shape[0] * cfg.decimation)


def compile_all(jobs: dict) -> tuple[dict, dict, dict]:
    """``{name: (jitted, args)}`` lowered one after another here and compiled at once on worker threads (XLA
    compiles outside the GIL, as ``ddpg_jax.core.utils.compile_concurrently``): (executables, each one's
    lower + compile seconds, measured while the others compile too; errors by name)."""
    from concurrent.futures import ThreadPoolExecutor

    def timed(lowered, lower_s):
        t0 = time.perf_counter()
        return lowered.compile(), lower_s + time.perf_counter() - t0

    futures, errors = {}, {}
    with ThreadPoolExecutor(max_workers=max(1, len(jobs))) as pool:
        for name, (fn, fn_args) in jobs.items():
            t0 = time.perf_counter()
            try:
                lowered = fn.lower(*fn_args)
            except Exception as err:  # noqa: BLE001 - recorded, the others go on
                errors[name] = f"{type(err).__name__}: {err}"[:1000]
                continue
            futures[name] = pool.submit(timed, lowered, time.perf_counter() - t0)
        done, seconds = {}, {}
        for name, future in futures.items():
            try:
                done[name], seconds[name] = future.result()
            except Exception as err:  # noqa: BLE001
                errors[name] = f"{type(err).__name__}: {err}"[:1000]
    return done, seconds, errors


# ------------------------------------------------------------------------------------ the run
def run(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ddpg_jax.envs import task
    from ddpg_jax.envs.task import ReachConfig
    from ddpg_jax.model.robot import load_robot

    robot = load_robot(args.robot)
    cfg = ReachConfig()
    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    lo, hi, vel, eff = f32(robot.q_min), f32(robot.q_max), f32(robot.vel_max), f32(robot.effort_max)

    def control(q, a):
        return task.control(q, jnp.clip(a, -1.0, 1.0), lo, hi, vel, eff, cfg, jnp)

    sizes = list(args.num_envs)
    lanes = max(1, min(args.check_lanes, sizes[0] // len(STREAMS)))
    check = lanes * len(STREAMS)
    calls = -(-args.check_steps // args.steps) if args.check_steps and sizes[0] >= len(STREAMS) else 0
    q_check, a_check = check_streams(robot, lanes, max(calls, 1) * args.steps, args.seed)
    rng = np.random.default_rng(args.seed + 1)
    options = [build(spec, robot) for spec in args.options]

    # inputs per size: random starts in the range, random actions; the check lanes first
    inputs = {}
    for n in sizes:
        q0 = rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max), (n, 6)).astype(np.float32)
        acts = rng.uniform(-1, 1, (args.steps, n, 6)).astype(np.float32)
        if n >= check:
            q0[:check] = q_check
        inputs[n] = (q0, acts)

    jobs, programs, failures = {}, {}, {}
    t0 = time.perf_counter()
    for o in options:
        if o.skipped:
            continue
        for n in sizes:
            try:
                fn = rollout_fn(o.physics, control, args.steps, min(check, n))
                state = jax.jit(jax.vmap(o.physics.init))(f32(inputs[n][0]))
                acts = f32(inputs[n][1])
                programs[o.option, n] = (fn, state, acts)
                jobs[f"{o.option}@{n}"] = (fn, (state, acts))
            except Exception as err:  # noqa: BLE001 - recorded, the others go on
                failures[o.option, n] = f"{type(err).__name__}: {err}"[:1000]
    print(f"{len(jobs)} programs built in {time.perf_counter() - t0:.0f} s; compiling them at once ...", flush=True)
    t0 = time.perf_counter()
    compiled, compile_s, errors = compile_all(jobs)
    for name, err in errors.items():
        option, n = name.rsplit("@", 1)
        failures[option, int(n)] = err
    compiled = {(name.rsplit("@", 1)[0], int(name.rsplit("@", 1)[1])): exe for name, exe in compiled.items()}
    all_compile_s = time.perf_counter() - t0
    print(f"compiled in {all_compile_s:.0f} s (all at once)", flush=True)

    rows = []
    for o in options:
        for n in sizes:
            row = {"option": o.option, "num_envs": n, "steps": args.steps}
            if o.skipped:
                rows.append({**row, "status": "skipped", "reason": o.skipped})
                continue
            if (o.option, n) in failures:
                rows.append({**row, "status": "error", "error": failures[o.option, n]})
                continue
            exe, (_, state, acts) = compiled[o.option, n], programs[o.option, n]
            try:
                t = _common.time_fn(exe, state, acts, repeats=args.repeats)
            except Exception as err:  # noqa: BLE001 - e.g. out of memory at the largest size
                rows.append({**row, "status": "error", "error": f"{type(err).__name__}: {err}"[:1000]})
                continue
            t.pop("output")
            ms = t["median_s"] * 1e3 / args.steps
            rows.append({**row, "status": "ok", "compile_s": compile_s[f"{o.option}@{n}"], "ms_per_control_step": ms, "control_steps_per_s": n / (ms * 1e-3),
                         "physics_steps_per_s": n * cfg.decimation / (ms * 1e-3), "median_s": t["median_s"], "times_s": t["times_s"],
                         "first_call_s": t["warmup_s"][0]})  # fmt: skip
            print(f"{o.option} @ {n}: {ms:.3f} ms per control step", flush=True)
    for r in rows:
        full = next((x for x in rows if x["option"] == "mjx:full" and x["num_envs"] == r["num_envs"] and x["status"] == "ok"), None)
        if full and r["status"] == "ok":
            r["speedup_over_mjx_full"] = full["ms_per_control_step"] / r["ms_per_control_step"]

    checks: dict[str, Any] = {}
    if calls:
        steps = calls * args.steps
        ref, active = c_mujoco(robot, q_check, a_check[:steps])
        trajectories = {}
        n = sizes[0]
        for o in options:
            if (o.option, n) not in compiled:
                continue
            exe, (_, state, acts) = compiled[o.option, n], programs[o.option, n]
            acts = np.array(inputs[n][1])
            qs = []
            for c in range(calls):
                acts[:, :check] = a_check[c * args.steps : (c + 1) * args.steps]
                state, q = exe(state, f32(acts))
                qs.append(np.asarray(q))
            trajectories[o.option] = np.concatenate(qs)
        for option, q in trajectories.items():
            per = {}
            for k, stream in enumerate(STREAMS):
                lanes_k = slice(k * lanes, (k + 1) * lanes)
                per[stream] = {"vs_c_mujoco": float(np.abs(q[:, lanes_k] - ref[:, lanes_k]).max())}
                if "mjx:full" in trajectories:
                    per[stream]["vs_mjx_full"] = float(np.abs(q[:, lanes_k] - trajectories["mjx:full"][:, lanes_k]).max())
            checks[option] = per
        limit_share = {s: float(active[k * lanes : (k + 1) * lanes].mean()) for k, s in enumerate(STREAMS)}
        checks = {"steps": steps, "lanes_per_stream": lanes, "limit_row_share": limit_share, "errors": checks}
    return {
        "robot": args.robot,
        "config": {"num_envs": sizes, "steps": args.steps, "repeats": args.repeats, "check_steps": args.check_steps,
                   "options": args.options, "seed": args.seed, "decimation": cfg.decimation, "physics_dt": cfg.physics_dt},
        "compile_all_s": all_compile_s,
        "rows": rows,
        "check": checks,
    }  # fmt: skip


def render(payload: dict) -> str:
    lines = [
        f"## physics_speed on {payload['device']['device_kind']} ({payload['robot']}, {payload['config']['steps']} control steps per call)",
        "",
    ]
    table = [{**r, "what": r.get("status") if r["status"] != "ok" else None} for r in payload["rows"]]
    lines.append(
        _common.markdown_table(
            table,
            [("option", "option"), ("envs", "num_envs"), ("ms per control step", "ms_per_control_step"),
             ("control steps/s", "control_steps_per_s"), ("x mjx:full", "speedup_over_mjx_full"), ("status", "what")],
        )
    )  # fmt: skip
    check = payload.get("check") or {}
    if check:
        share = ", ".join(f"{s} {v:.1%}" for s, v in check["limit_row_share"].items())
        lines += ["", f"Joint error [rad], max over {check['steps']} control steps, {check['lanes_per_stream']} envs per stream "
                      f"(C MuJoCo's substeps with a limit row: {share}); against C MuJoCo / against mjx:full:", ""]  # fmt: skip
        table = [{"option": o, **{s: f"{e[s]['vs_c_mujoco']:.2e} / {e[s].get('vs_mjx_full', float('nan')):.2e}" for s in STREAMS}}
                 for o, e in check["errors"].items()]  # fmt: skip
        lines.append(_common.markdown_table(table, ["option", *STREAMS]))
    return "\n".join(lines)


def main(argv=None) -> dict:
    args = parse_args(argv)
    from ddpg_jax.core import utils

    if args.cache:
        utils.enable_compilation_cache()
    info = _common.device_info()
    print(
        f"device: {info['device_kind']} ({info['backend']}), jax {info['versions']['jax']}, mujoco-mjx {info['versions']['mujoco-mjx']}",
        flush=True,
    )
    t0 = time.perf_counter()
    payload = run(args)
    payload["wall_s"] = time.perf_counter() - t0
    path = _common.save_results("physics_speed", payload, args.out_dir, info=info)
    print()
    print(render({**payload, "device": info}))
    print(f"\nsaved {path} ({payload['wall_s']:.0f} s)")
    return {**payload, "path": str(path)}


if __name__ == "__main__":
    result = main()
    sys.exit(1 if any(r["status"] == "error" for r in result["rows"]) else 0)
