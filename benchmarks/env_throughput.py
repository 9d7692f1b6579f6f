"""Throughput of the MJX reach environment against bare MJX physics of the same model.

For each batch size ``num_envs`` two jitted programs are built and timed:

* ``env``: ``lax.scan`` over ``steps`` control steps of ``jax.vmap(env.step)`` (action rule,
  ``decimation`` MJX substeps, kinematics, reward, flags, auto-reset), from ``jax.vmap(env.reset)``;
* ``bare``: the same ``mjx.Model`` (``env.physics.model``), ``lax.scan`` over control steps of a
  vmapped function that only sets ``ctrl`` (by the same action rule) and runs the ``decimation``
  ``mjx.step`` substeps; no task logic. It starts from the env's reset physics states.

Actions are random in [-1, 1] (drawn inside the scan from a carried key, so nothing crosses to the
host) or zero (``--actions zero``); both programs draw the same actions, so while no episode ends
the two trajectories are the same physics and their final ``qpos`` must agree (``max_dq``).
Each program is compiled ahead of time (``compile_s``: trace + lower + compile), run once more as
a warm-up (``first_run_s``, excluded) and timed ``--repeats`` times with ``jax.block_until_ready``;
the median gives control steps/s (``num_envs * steps / median``) and physics steps/s
(x ``decimation``). Out-of-memory at a size is caught, recorded and the sweep goes on.

``--variants`` times the bare program with settings meant to keep the physics the same, and
reports each against the untuned bare reference at the same size (speed-up and ``max_dq``):

* ``iterations=K``, ``ls_iterations=K``, ``tolerance=X``: the constraint solver's limits on the
  model (contacts are off, so only joint-limit rows exist). Under ``vmap`` MJX's line search runs
  all ``ls_iterations`` as selects and the Newton loop runs until every env has converged;
* ``unroll=K`` (control-step scan), ``substep_unroll=K`` (substep scan);
* ``xla_flags=...``: XLA flags are read once when JAX starts, so such a variant re-runs this
  script in a subprocess with ``XLA_FLAGS`` extended (before this process touches the device);
  it must come last in its spec, e.g. ``ls_iterations=8,xla_flags=--xla_gpu_enable_latency_hiding_scheduler=true``.

Keys join with commas; ``--variants suggested`` expands to a set worth trying on a GPU. Every
variant compiles once per size: restrict them with ``--variant-num-envs``.

Run (default sweep 8 1024 4096 16384 65536 envs x 50 steps; fits one 10-minute GPU call)::

    python benchmarks/env_throughput.py
    python benchmarks/env_throughput.py --variants suggested --variant-num-envs 4096 65536
    python benchmarks/env_throughput.py --quick            # CPU: 8 and 16 envs, 5 steps

On the device machine (carry the venv's wheels per ../shared/tools/device-wheels.sh)::

    python benchmarks/env_throughput.py --out-dir $OUT

Results go to ``<out-dir>/env_throughput-<device>.json`` with the device info; a Markdown table
is printed last.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

try:  # imported as benchmarks.env_throughput (tests) or run as a script from benchmarks/
    from benchmarks import _common
except ImportError:  # pragma: no cover - script mode
    import _common

DEFAULT_NUM_ENVS = (8, 1024, 4096, 16384, 65536)
QUICK_NUM_ENVS = (8, 16)
QUICK_STEPS = 5
QUICK_REPEATS = 3
SUGGESTED_VARIANTS = (
    "ls_iterations=8",
    "iterations=4,ls_iterations=8",
    "iterations=1,ls_iterations=4",
    "substep_unroll=4",
    "unroll=2,substep_unroll=4",
    "xla_flags=--xla_gpu_enable_latency_hiding_scheduler=true",
)
MODEL_KEYS = {"iterations": int, "ls_iterations": int, "tolerance": float}
SCAN_KEYS = {"unroll": int, "substep_unroll": int}


# ------------------------------------------------------------------------------------ arguments
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ur5e-reach", help="registered environment name (MJX backend)")
    p.add_argument("--num-envs", type=int, nargs="+", default=None, help=f"batch sizes (default {' '.join(map(str, DEFAULT_NUM_ENVS))})")
    p.add_argument("--steps", type=int, default=None, help="control steps per timed call (default 50)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per program, median reported (default 5)")
    p.add_argument("--actions", choices=("random", "zero"), default="random", help="action stream inside the scan")
    p.add_argument("--programs", nargs="+", choices=("env", "bare"), default=["env", "bare"], help="which programs to time")
    p.add_argument("--variants", nargs="*", default=[], help="bare-program settings to try (see the module doc), or 'suggested'")
    p.add_argument("--variant-num-envs", type=int, nargs="+", default=None, help="sizes for the variants (default: all of --num-envs)")
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR, help="folder for the JSON results")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", action="store_true", help="use the persistent compilation cache (compile_s then measures cache loads)")
    p.add_argument(
        "--quick", action="store_true", help=f"tiny CPU run: {QUICK_NUM_ENVS} envs, {QUICK_STEPS} steps, {QUICK_REPEATS} repeats"
    )
    args = p.parse_args(argv)
    if args.num_envs is None:
        args.num_envs = list(QUICK_NUM_ENVS if args.quick else DEFAULT_NUM_ENVS)
    if args.steps is None:
        args.steps = QUICK_STEPS if args.quick else 50
    if args.repeats is None:
        args.repeats = QUICK_REPEATS if args.quick else 5
    if args.variants == ["suggested"]:
        args.variants = list(SUGGESTED_VARIANTS)
    if args.variant_num_envs is None:
        args.variant_num_envs = list(args.num_envs)
    if min(args.num_envs + args.variant_num_envs) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("--num-envs, --variant-num-envs, --steps and --repeats must be >= 1")
    for spec in args.variants:
        try:
            parse_variant(spec)
        except ValueError as e:
            p.error(str(e))
    return args


def parse_variant(spec: str) -> dict[str, Any]:
    """``"iterations=4,ls_iterations=8,xla_flags=--a=1 --b"`` -> ``{"iterations": 4, ...}``.

    ``xla_flags`` takes the rest of the string (flags contain ``=`` and may contain commas).
    """
    out: dict[str, Any] = {}
    rest = spec.strip()
    while rest:
        if rest.startswith("xla_flags="):
            out["xla_flags"] = rest[len("xla_flags=") :].strip()
            if not out["xla_flags"]:
                raise ValueError(f"variant {spec!r}: xla_flags is empty")
            break
        item, _, rest = rest.partition(",")
        key, eq, value = item.partition("=")
        key = key.strip()
        kinds = {**MODEL_KEYS, **SCAN_KEYS}
        if not eq or key not in kinds:
            raise ValueError(f"variant {spec!r}: bad item {item!r}; allowed keys: {sorted(kinds) + ['xla_flags']} as key=value")
        try:
            out[key] = kinds[key](value)
        except ValueError:
            raise ValueError(f"variant {spec!r}: {key}={value!r} is not a {kinds[key].__name__}") from None
        if key != "tolerance" and out[key] < 1:
            raise ValueError(f"variant {spec!r}: {key} must be >= 1")
    if not out:
        raise ValueError("empty variant")
    return out


# ------------------------------------------------------------------------------------ programs
def draw_actions(kind: str, key, num_envs: int):
    """The next key and a (num_envs, 6) float32 action batch: uniform in [-1, 1], or zeros."""
    import jax
    import jax.numpy as jnp

    if kind == "zero":
        return key, jnp.zeros((num_envs, 6), jnp.float32)
    key, sub = jax.random.split(key)
    return key, jax.random.uniform(sub, (num_envs, 6), jnp.float32, -1.0, 1.0)


def env_rollout(env, steps: int, actions: str, unroll: int = 1) -> Callable:
    """Jitted ``(state, key) -> state`` running ``steps`` control steps of ``vmap(env.step)``."""
    import jax

    step = jax.vmap(env.step)

    def rollout(state, key):
        n = state.obs.shape[0]

        def body(carry, _):
            s, k = carry
            k, a = draw_actions(actions, k, n)
            return (step(s, a), k), None

        (state, _), _ = jax.lax.scan(body, (state, key), None, length=steps, unroll=unroll)
        return state

    return jax.jit(rollout)


def env_ctrl_fn(env) -> Callable:
    """The env's action rule ``(qpos, action) -> ctrl`` (clip and scale; no task state)."""
    import jax.numpy as jnp

    from ddpg_jax.envs import task

    def ctrl(q, a):
        a = jnp.clip(a, -1.0, 1.0)
        return task.control(q, a, env.q_min, env.q_max, env.vel_max, env.effort_max, env.config, jnp)

    return ctrl


def bare_rollout(model, ctrl_fn: Callable, decimation: int, steps: int, actions: str, unroll: int = 1, substep_unroll: int = 1) -> Callable:
    """Jitted ``(data, key) -> data``: per control step set ``ctrl`` and run ``decimation`` ``mjx.step``."""
    import jax

    from ddpg_jax.core import utils

    mjx = utils.quiet_mjx_import()

    def physics_step(d, a):
        d = d.replace(ctrl=ctrl_fn(d.qpos, a).astype(d.ctrl.dtype))
        d, _ = jax.lax.scan(lambda x, _: (mjx.step(model, x), None), d, None, length=decimation, unroll=substep_unroll)
        return d

    step = jax.vmap(physics_step)

    def rollout(data, key):
        n = data.qpos.shape[0]

        def body(carry, _):
            d, k = carry
            k, a = draw_actions(actions, k, n)
            return (step(d, a), k), None

        (data, _), _ = jax.lax.scan(body, (data, key), None, length=steps, unroll=unroll)
        return data

    return jax.jit(rollout)


def tuned_model(model, iterations: int | None = None, ls_iterations: int | None = None, tolerance: float | None = None):
    """``model`` with the constraint solver's iteration limits / tolerance replaced (static ints)."""
    import jax.numpy as jnp

    changes: dict[str, Any] = {}
    if iterations is not None:
        changes["iterations"] = int(iterations)
    if ls_iterations is not None:
        changes["ls_iterations"] = int(ls_iterations)
    if tolerance is not None:
        changes["tolerance"] = jnp.asarray(tolerance, model.opt.tolerance.dtype)
    return model.replace(opt=model.opt.replace(**changes)) if changes else model


def model_summary(env) -> dict[str, Any]:
    m = env.physics.mj_model
    return {
        "nq": int(m.nq),
        "nbody": int(m.nbody),
        "nu": int(m.nu),
        "timestep": float(m.opt.timestep),
        "decimation": int(env.physics.decimation),
        "integrator": int(m.opt.integrator),
        "solver": int(m.opt.solver),
        "iterations": int(m.opt.iterations),
        "ls_iterations": int(m.opt.ls_iterations),
        "tolerance": float(m.opt.tolerance),
        "contacts": not bool(m.opt.disableflags & 16),  # mjDSBL_CONTACT
        "action_mode": env.config.action_mode,
        "payload": bool(env.physics.with_payload),
    }


# ------------------------------------------------------------------------------------ measuring
def is_oom(exc: BaseException) -> bool:
    text = f"{type(exc).__name__}: {exc}".lower()
    return any(s in text for s in ("resource_exhausted", "out of memory", "resource exhausted", "oom when allocating"))


def measure(jitted: Callable, args: tuple, repeats: int, num_envs: int, steps: int, decimation: int) -> tuple[dict[str, Any], Any]:
    """Compile ahead of time, warm up, time; returns (row, last output)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    t = _common.time_fn(compiled, *args, repeats=repeats)
    out = t.pop("output")
    ctrl = num_envs * steps / t["median_s"]
    row = {
        "status": "ok",
        "compile_s": compile_s,
        "first_run_s": t["warmup_s"][0],
        "median_s": t["median_s"],
        "min_s": t["min_s"],
        "times_s": t["times_s"],
        "control_steps_per_s": ctrl,
        "physics_steps_per_s": ctrl * decimation,
    }
    return row, out


def _failure(exc: BaseException) -> dict[str, Any]:
    msg = f"{type(exc).__name__}: {exc}"
    return {"status": "oom" if is_oom(exc) else "error", "error": msg[:2000]}


def _max_abs_diff(a, b) -> float:
    import numpy as np

    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return float(np.max(d)) if d.size else 0.0


def _nonfinite(qpos) -> int:
    import numpy as np

    return int(np.sum(~np.all(np.isfinite(np.asarray(qpos)), axis=-1)))


def run_size(env, num_envs: int, args, variants: list[str]) -> tuple[list[dict], list[dict]]:
    """Time the programs (and in-process variants) at one batch size: (rows, variant rows)."""
    import jax
    import numpy as np

    decimation = env.physics.decimation
    common = {"num_envs": num_envs, "steps": args.steps, "decimation": decimation}
    rows: list[dict] = []
    vrows: list[dict] = []
    key = jax.random.key(args.seed)
    k_reset, k_act = jax.random.split(key)
    try:
        state0 = jax.block_until_ready(jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, num_envs)))
    except Exception as exc:  # noqa: BLE001 - recorded, the sweep goes on
        fail = _failure(exc)
        del exc
        gc.collect()
        rows += [{"program": p, **common, **fail} for p in args.programs]
        vrows += [{"variant": v, **common, **fail} for v in variants]
        return rows, vrows

    q_env = q_bare = None
    ctrl_fn = env_ctrl_fn(env)
    if "env" in args.programs:
        try:
            row, out = measure(env_rollout(env, args.steps, args.actions), (state0, k_act), args.repeats, num_envs, args.steps, decimation)
            q_env = np.asarray(out.physics.qpos)
            row["episode_resets"] = int(np.sum(np.asarray(out.task.t) != args.steps))
            row["nonfinite_envs"] = _nonfinite(q_env)
            del out
        except Exception as exc:  # noqa: BLE001
            row = _failure(exc)
            del exc
        gc.collect()
        rows.append({"program": "env", **common, **row})
    need_bare = "bare" in args.programs or bool(variants)
    if need_bare:
        try:
            fn = bare_rollout(env.physics.model, ctrl_fn, decimation, args.steps, args.actions)
            row, out = measure(fn, (state0.physics, k_act), args.repeats, num_envs, args.steps, decimation)
            q_bare = np.asarray(out.qpos)
            row["nonfinite_envs"] = _nonfinite(q_bare)
            del out
        except Exception as exc:  # noqa: BLE001
            row = _failure(exc)
            del exc
        gc.collect()
        rows.append({"program": "bare", **common, **row})
    bare_row = rows[-1] if need_bare else None

    for spec in variants:
        v = parse_variant(spec)
        try:
            model = tuned_model(env.physics.model, v.get("iterations"), v.get("ls_iterations"), v.get("tolerance"))
            fn = bare_rollout(model, ctrl_fn, decimation, args.steps, args.actions, v.get("unroll", 1), v.get("substep_unroll", 1))
            row, out = measure(fn, (state0.physics, k_act), args.repeats, num_envs, args.steps, decimation)
            q = np.asarray(out.qpos)
            row["nonfinite_envs"] = _nonfinite(q)
            row["max_dq_vs_bare"] = _max_abs_diff(q, q_bare) if q_bare is not None else None
            del out
        except Exception as exc:  # noqa: BLE001
            row = _failure(exc)
            del exc
        gc.collect()
        vrows.append({"variant": spec, **common, **row, **_speedup(row, bare_row)})
    del state0
    gc.collect()
    env_row = next((r for r in rows if r["program"] == "env"), None)
    if q_env is not None and q_bare is not None and env_row.get("episode_resets") == 0:
        env_row["max_dq_vs_bare"] = _max_abs_diff(q_env, q_bare)
    return rows, vrows


def _speedup(row: dict, bare_row: dict | None) -> dict[str, Any]:
    ok = row.get("status") == "ok" and bare_row is not None and bare_row.get("status") == "ok"
    return {"speedup_over_bare": row["control_steps_per_s"] / bare_row["control_steps_per_s"] if ok else None}


def run_xla_variant(spec: str, args) -> list[dict]:
    """Run a variant with extra ``XLA_FLAGS`` in a fresh process (flags are read at JAX start)."""
    v = parse_variant(spec)
    flags = v.pop("xla_flags")
    inner = ",".join(f"{k}={val}" for k, val in v.items())
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flags).strip()
    sizes = [str(n) for n in args.variant_num_envs]
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--env", args.env, "--programs", "bare", "--num-envs", *sizes,
               "--steps", str(args.steps), "--repeats", str(args.repeats), "--actions", args.actions,
               "--seed", str(args.seed), "--out-dir", tmp]  # fmt: skip
        if inner:
            cmd += ["--variants", inner]
        if args.cache:
            cmd.append("--cache")
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        files = list(Path(tmp).glob("env_throughput-*.json"))
        if proc.returncode != 0 or not files:
            tail = (proc.stdout + proc.stderr)[-2000:]
            return [
                {"variant": spec, "num_envs": n, "status": "error", "error": f"subprocess rc={proc.returncode}: {tail}"}
                for n in args.variant_num_envs
            ]
        sub = json.loads(files[0].read_text())
    print(f"  subprocess for {spec!r}: {time.perf_counter() - t0:.0f} s", flush=True)
    picked = sub["variants"] if inner else [r for r in sub["results"] if r["program"] == "bare"]
    keep = ("num_envs", "steps", "decimation", "status", "error", "compile_s", "first_run_s", "median_s", "min_s", "times_s",
            "control_steps_per_s", "physics_steps_per_s", "nonfinite_envs")  # fmt: skip
    out = []
    for r in picked:
        row = {"variant": spec, **{k: r[k] for k in keep if k in r}, "subprocess": True}
        row["max_dq_vs_bare"] = r.get("max_dq_vs_bare")  # within the subprocess: vs its untuned bare
        out.append(row)
    return out


# ------------------------------------------------------------------------------------ report
def summarize(rows: list[dict]) -> list[dict]:
    """One line per size: env and bare throughput and their ratio."""
    by_size: dict[int, dict] = {}
    for r in rows:
        s = by_size.setdefault(r["num_envs"], {"num_envs": r["num_envs"]})
        p = r["program"]
        s[f"{p}_status"] = r["status"]
        for k in ("control_steps_per_s", "physics_steps_per_s", "compile_s", "median_s"):
            s[f"{p}_{k}"] = r.get(k)
        if p == "env":
            s["env_bare_max_dq"] = r.get("max_dq_vs_bare")
    for s in by_size.values():
        e, b = s.get("env_control_steps_per_s"), s.get("bare_control_steps_per_s")
        s["env_over_bare"] = e / b if e and b else None
    return [by_size[n] for n in sorted(by_size)]


def render(payload: dict) -> str:
    dev = payload["device_kind"]
    cfg = payload["config"]
    lines = [
        f"## env_throughput on {dev} ({cfg['env']}, {cfg['steps']} control steps x {cfg['decimation']} substeps, {cfg['actions']} actions)",
        "",
    ]
    table = []
    for s in payload["summary"]:
        table.append({
            "num_envs": s["num_envs"],
            "env": s.get("env_control_steps_per_s") if s.get("env_status") == "ok" else s.get("env_status"),
            "bare": s.get("bare_control_steps_per_s") if s.get("bare_status") == "ok" else s.get("bare_status"),
            "phys": s.get("bare_physics_steps_per_s"),
            "ratio": s.get("env_over_bare"),
            "env_c": s.get("env_compile_s"),
            "bare_c": s.get("bare_compile_s"),
            "env_ms": None if s.get("env_median_s") is None else s["env_median_s"] * 1e3,
            "bare_ms": None if s.get("bare_median_s") is None else s["bare_median_s"] * 1e3,
            "dq": s.get("env_bare_max_dq"),
        })  # fmt: skip
    lines.append(_common.markdown_table(table, [
        ("envs", "num_envs"), ("env ctrl steps/s", "env"), ("bare ctrl steps/s", "bare"), ("bare phys steps/s", "phys"),
        ("env/bare", "ratio"), ("env compile s", "env_c"), ("bare compile s", "bare_c"),
        ("env ms/call", "env_ms"), ("bare ms/call", "bare_ms"), ("max dq env-bare", "dq"),
    ]))  # fmt: skip
    if payload["variants"]:
        vt = []
        for r in payload["variants"]:
            vt.append({
                "variant": r["variant"], "num_envs": r["num_envs"],
                "m": r.get("control_steps_per_s") if r.get("status") == "ok" else r.get("status"),
                "x": r.get("speedup_over_bare"), "c": r.get("compile_s"), "dq": r.get("max_dq_vs_bare"),
            })  # fmt: skip
        lines += ["", "Bare-program variants (x bare = over the untuned bare program at the same size):", ""]
        lines.append(_common.markdown_table(vt, [("variant", "variant"), ("envs", "num_envs"), ("ctrl steps/s", "m"),
                                                 ("x bare", "x"), ("compile s", "c"), ("max dq", "dq")]))  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the sweep; returns the saved payload with ``"path"`` (the JSON file) added."""
    args = parse_args(argv)
    xla_variants = [s for s in args.variants if "xla_flags" in parse_variant(s)]
    local_variants = [s for s in args.variants if s not in xla_variants]
    # Subprocess variants first: this process has not started JAX's backend yet, so on a GPU it
    # holds no preallocated memory the child would need.
    sub_rows: list[dict] = []
    for spec in xla_variants:
        print(f"variant {spec!r} in a subprocess ...", flush=True)
        sub_rows += run_xla_variant(spec, args)

    import jax

    from ddpg_jax.core import utils
    from ddpg_jax.envs import make_env

    if args.cache:
        utils.enable_compilation_cache()
    info = _common.device_info()
    print(f"device: {info['device_kind']} ({info['backend']} x{info['device_count']}), jax {info['versions']['jax']}", flush=True)
    env = make_env(args.env, backend="mjx")
    rows: list[dict] = []
    vrows: list[dict] = []
    for n in args.num_envs:
        t0 = time.perf_counter()
        here = [v for v in local_variants if n in args.variant_num_envs]
        r, v = run_size(env, n, args, here)
        rows += r
        vrows += v
        brief = ", ".join(
            f"{x['program']} {x['control_steps_per_s']:.4g} ctrl steps/s" if x["status"] == "ok" else f"{x['program']} {x['status']}"
            for x in r
        )
        print(f"num_envs={n}: {brief} ({time.perf_counter() - t0:.0f} s)", flush=True)
    for n in sorted({r["num_envs"] for r in rows} & set(args.variant_num_envs)):  # subprocess rows vs this process's bare
        bare = next((r for r in rows if r["num_envs"] == n and r["program"] == "bare"), None)
        for r in sub_rows:
            if r["num_envs"] == n:
                r.update(_speedup(r, bare))
    vrows += sub_rows
    vrows.sort(key=lambda r: (r["num_envs"], args.variants.index(r["variant"])))

    payload = {
        "device_kind": info["device_kind"],
        "config": {
            "env": args.env,
            "num_envs": args.num_envs,
            "steps": args.steps,
            "repeats": args.repeats,
            "actions": args.actions,
            "programs": args.programs,
            "variants": args.variants,
            "variant_num_envs": args.variant_num_envs,
            "seed": args.seed,
            "compilation_cache": bool(jax.config.jax_compilation_cache_dir),
            "decimation": env.physics.decimation,
            "model": model_summary(env),
        },
        "summary": summarize(rows),
        "results": rows,
        "variants": vrows,
        "notes": [
            "control_steps_per_s = num_envs * steps / median_s; physics_steps_per_s = that x decimation.",
            "compile_s = trace + lower + compile of the whole scan (ahead of time); first_run_s is the excluded warm-up call.",
            "env_over_bare = env control steps/s over bare control steps/s at the same size (1 = task logic free).",
            "max dq env-bare: largest |qpos| difference of the final states when no episode ended in the rollout "
            "(same actions, so the same physics); variants: vs the untuned bare program.",
            "XLA flags are read at JAX start: xla_flags variants ran in a subprocess; device.xla_flags is this process's.",
        ],
    }
    path = _common.save_results("env_throughput", payload, args.out_dir, info=info)
    print()
    print(render(payload))
    print(f"\nsaved {path}")
    jax.clear_caches()
    return {**payload, "path": str(path)}


if __name__ == "__main__":
    result = main()
    bad = [r for r in result["results"] + result["variants"] if r.get("status") == "error"]
    sys.exit(1 if bad else 0)
