"""The multi-device checks of tests/test_multidevice.py, run in a process with 4 virtual CPU devices.

    python tests/_multidevice_checks.py OUT_DIR   # adds --xla_force_host_platform_device_count=4 to XLA_FLAGS

JAX reads the device count when it starts, so this runs in its own process (pytest's has one
device). It measures, it does not judge: the test asserts on the JSON printed as the last line
(and on the run directories and arrays left in OUT_DIR). One process pays the start-up and the
compiles once (the persistent cache keys on the process's device topology, so nothing compiled
here serves the one-device processes, nor the other way round: keep the programs few).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):  # 4 virtual CPU devices
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _small_run import SMALL, to_numpy  # noqa: E402
from jax.sharding import Mesh  # noqa: E402
from jax.sharding import PartitionSpec as P

from ddpg_jax.core import utils  # noqa: E402
from ddpg_jax.learn import parallel
from ddpg_jax.learn.learner import Learner, LearnerConfig  # noqa: E402
from ddpg_jax.runs import checkpoint

utils.enable_compilation_cache()
DEVICES = 4


def rel_err(a, b) -> float:
    """max |a - b| / max |b| over every leaf of two trees (0 where both are 0)."""
    worst = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        diff = np.max(np.abs(x - y), initial=0.0)
        worst = max(worst, diff / max(np.max(np.abs(y), initial=0.0), 1e-30) if diff else 0.0)
    return worst


def trees_equal(a, b) -> bool:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    return ta == tb and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(la, lb)
    )


def replicas_identical(tree) -> bool:
    """Every device's copy of every (replicated) leaf is the same, bit for bit."""
    for leaf in jax.tree.leaves(tree):
        copies = parallel.device_copies(leaf)
        if len(copies) < 2 or not all(np.array_equal(copies[0], c) for c in copies[1:]):
            return False
    return True


# ------------------------------------------------------------------------------- one update
def metric_err(a: dict, b: dict) -> float:
    """max |a - b| / max(|b|, 1) over the metrics: means of O(1) terms, some of which cancel to
    near zero (a TD target's mean of -0.0015 from terms of size 1), compared at the terms' scale."""
    return max(abs(float(a[k]) - float(b[k])) / max(abs(float(b[k])), 1.0) for k in b)


def update_equivalence() -> dict:
    """One update on 1 device with a global batch against 4 devices holding a quarter each.

    The learner is the default preset's DDPG update (LayerNorm critic, gradient clipping, the
    pre-activation penalty), as the training runs below use. Its parameters are perturbed away
    from the init first: Adam's first step from a zero bias is -lr g / (|g| + eps), a sign-like
    step whose value at an element with a near-cancelling g is that element's float32 rounding,
    not the averaging; non-zero parameters (as after any training) measure the update at the
    parameters' scale. Adam's moments after the step are (1 - b1) g and (1 - b2) g^2: the averaged
    gradient itself is compared through them (a psum instead of the pmean would be 4x off there).
    A missing reduction would make the devices' parameters drift apart: the runs' replica check.
    """
    mesh = Mesh(np.asarray(jax.devices()[:DEVICES]), (parallel.AXIS,))
    cfg = LearnerConfig(algo="ddpg", gamma=0.95, tau=0.01, max_grad_norm=1.0, preactivation_penalty=1.0)
    learner = Learner(cfg, 24, 6, hidden=(32, 32), critic_layer_norm=True)
    rng = np.random.default_rng(7)  # host batch: no JAX program per array
    batch_size = 64  # 16 per device: the 4 shards concatenated are the 1-device batch
    batch = {
        "obs": rng.normal(size=(batch_size, 24)).astype(np.float32),
        "action": rng.uniform(-1.0, 1.0, (batch_size, 6)).astype(np.float32),
        "reward": rng.normal(size=batch_size).astype(np.float32),
        "next_obs": rng.normal(size=(batch_size, 24)).astype(np.float32),
        "terminated": (rng.uniform(size=batch_size) < 0.2).astype(np.float32),
    }

    def perturbed_state(key):
        k_init, k_noise = jax.random.split(key)
        init = learner.init(k_init)
        leaves, treedef = jax.tree.flatten((init.actor, init.critic))
        noisy = [x + 0.05 * jax.random.normal(k, x.shape) for x, k in zip(leaves, jax.random.split(k_noise, len(leaves)))]
        actor, critic = jax.tree.unflatten(treedef, noisy)
        return init.replace(
            actor=actor,
            critic=critic,
            target_actor=actor,
            target_critic=critic,
            actor_opt=learner.actor_tx.init(actor),
            critic_opt=learner.critic_tx.init(critic),
        )

    @jax.jit  # the state and the one-device update in one program (one compile)
    def one_device(key, batch):
        state = perturbed_state(key)
        return (state, *learner.update(state, batch, key))

    four = jax.jit(
        jax.shard_map(
            lambda s, b, k: learner.update(s, b, k, axis_name=parallel.AXIS),
            mesh=mesh,
            in_specs=(P(), P(parallel.AXIS), P()),
            out_specs=(P(), P()),
            check_vma=False,
        )
    )
    key = jax.random.PRNGKey(7)
    state, s1, m1 = one_device(key, batch)
    s4, m4 = four(state, batch, key)

    def part(tree, name):
        """The leaves of Adam's first moments ("mu": the gradient), second ("nu": its square) or the rest."""
        kinds = {}
        for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
            key = jax.tree_util.keystr(path)
            kinds.setdefault("mu" if ".mu" in key else "nu" if ".nu" in key else "params", []).append(x)
        return kinds[name]

    return {
        "ddpg": {
            "state_rel_err": rel_err(s4, s1),
            **{f"{name}_rel_err": rel_err(part(s4, name), part(s1, name)) for name in ("params", "mu", "nu")},
            "metrics_err": metric_err(m4, m1),
            "moved_rel": rel_err((s1.actor, s1.critic), (state.actor, state.critic)),  # far beyond the tolerance
            "replicas_identical": replicas_identical(s4),
            "updates": int(s4.updates),
        }
    }


# ------------------------------------------------------------------------------- validation
def validation() -> dict:
    from ddpg_jax.learn.config import TrainConfig
    from ddpg_jax.learn.trainer import Trainer

    def message(**overrides):
        try:
            Trainer(TrainConfig.from_fields(**{**SMALL, **overrides}))  # validate() comes first: nothing compiles
        except ValueError as err:
            return str(err)
        return None

    return {
        "num_envs_3": message(devices=3),
        "batch_66": message(devices=4, batch_size=66),
        "devices_5": message(devices=5),
        "devices_two": message(devices="two"),
        "devices_0": message(devices=0),
        "devices_all": parallel.resolve_devices("all"),
        "devices_str_2": parallel.resolve_devices("2"),
    }


# ------------------------------------------------------------------------------- runs
def _lap(what, t0=[time.perf_counter(), time.process_time()]):  # noqa: B006 - clocks for the log on stderr
    now = [time.perf_counter(), time.process_time()]
    print(f"[multidevice] {what}: {now[0] - t0[0]:.1f} s wall, {now[1] - t0[1]:.1f} s CPU", file=sys.stderr, flush=True)
    t0[:] = now


def runs(out: Path) -> dict:
    from ddpg_jax.learn.config import TrainConfig
    from ddpg_jax.learn.trainer import Trainer
    from ddpg_jax.training.loop import train

    def config(devices):
        return TrainConfig.from_fields(**{**SMALL, "devices": devices})

    res = {}
    first = train(config(4), out / "four", progress=False, max_chunks=2)  # stops with a checkpoint at chunk 2
    _lap("4 devices, 2 chunks")
    state2 = first["state"]
    saved = to_numpy(state2)
    plain = Trainer(config(1)).learner.plain_actor_params(saved.policy)  # what the checkpoint holds as "actor" (the averaged policy)
    np.savez(out / "four_actor.npz", *jax.tree.leaves(plain))
    res["four"] = {
        "rows": [{k: r[k] for k in ("chunk", "updates", "critic_loss", "actor_loss", "episodes", "reward")} for r in first["rows"]],
        "learner_replicas_identical": replicas_identical(state2.learner),
        "key_and_counters_replicated": replicas_identical((state2.key, state2.env_steps, state2.buffer.cursor, state2.buffer.filled)),
        "buffer_shard_shape": list(state2.buffer.obs.addressable_shards[0].data.shape),
        "env_obs_shard_shape": list(state2.env.obs.addressable_shards[0].data.shape),
        "buffer_devices": len(state2.buffer.obs.sharding.device_set),
        # Each device explores its own envs with its own noise: the shards differ.
        "noise_shards_differ": not np.array_equal(*[np.asarray(s.data) for s in state2.noise.addressable_shards[:2]]),
    }
    shutil.copytree(out / "four", out / "resume4")

    # Other counts: the checkpoint of 4 devices restored on 2 and on 1 is the saved state, laid out
    # for that mesh (the test resumes it on 1 device in a one-device process).
    for devices in (2, 1):
        trainer = Trainer(config(devices))
        restored, step = checkpoint.restore(out / "four", "state", parallel.abstract_state(trainer))
        res[f"restore{devices}"] = {
            "restored_step": int(step),
            "restored_equals_saved": trees_equal(to_numpy(restored), saved),
            "buffer_devices": len(restored.buffer.obs.sharding.device_set),
            "buffer_shard_shape": list(restored.buffer.obs.addressable_shards[0].data.shape),
            "learner_devices": len(jax.tree.leaves(restored.learner)[0].sharding.device_set),
        }
        del restored

    # A zero-size leaf (MJX's Data.act when a model has no activations; orbax skips them) comes
    # back with the mesh's sharding, like the rest.
    mesh_sharding = jax.sharding.NamedSharding(Mesh(np.asarray(jax.devices()[:DEVICES]), (parallel.AXIS,)), P(parallel.AXIS))
    tree = {
        "obs": jax.device_put(np.arange(8.0, dtype=np.float32), mesh_sharding),
        "act": jax.device_put(np.zeros((8, 0), np.float32), mesh_sharding),
    }
    checkpoint.save(out / "zero_size", 1, tree, {"w": np.ones(3, np.float32)})
    back, _ = checkpoint.restore(
        out / "zero_size", "state", jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)
    )
    res["zero_size_leaf"] = {
        "shape": list(back["act"].shape),
        "sharded": back["act"].sharding == mesh_sharding,
        "other_equal": bool(np.array_equal(np.asarray(back["obs"]), np.arange(8.0))),
    }

    # Same count: save, restore and continue is continuing in memory, bit for bit.
    straight, _ = Trainer(config(4)).train_chunk(state2)  # (donates state2)
    straight = to_numpy(straight)
    del first, state2
    resumed = train(config(4), out / "resume4", resume=True, progress=False, max_chunks=1)
    res["resume4"] = {
        "bit_exact": trees_equal(straight, to_numpy(resumed["state"])),
        "learner_replicas_identical": replicas_identical(resumed["state"].learner),
        "rows": [{k: r[k] for k in ("chunk", "updates", "critic_loss", "actor_loss")} for r in resumed["rows"]],
        "stopped": resumed["stopped"],
    }
    _lap("resume on 4")
    return res


def main(out: Path) -> int:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report = {"device_count": jax.device_count(), "validation": validation()}
    _lap("start-up")
    report["update"] = update_equivalence()
    _lap("update equivalence")
    report["update_s"] = time.perf_counter() - t0
    report["runs"] = runs(out)
    report["total_s"] = time.perf_counter() - t0
    print(json.dumps(report, default=lambda x: None if isinstance(x, float) and not np.isfinite(x) else str(x)))
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
