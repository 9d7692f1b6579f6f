"""Export a trained actor to PyTorch: python scripts/export.py RUN_DIR

Writes three files side by side (default RUN_DIR/actor.pt):

  actor.pt    TorchScript (torch.jit.load), the metadata inside
  actor.pt2   torch.export program with a dynamic batch (torch.export.load)
  actor.json  the metadata: robot, MJCF, observation, action rule, timing,
              the joint range it was trained on, the run and its evaluation

Neither file needs ddpg_jax or JAX to load. Needs PyTorch: pip install ".[export]". Exit codes:
0 done, 2 bad input (one line, nothing written), 130 Ctrl-C. More: docs/deploy.md#export.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import tyro

from ddpg_jax.cli import exits, helptext
from ddpg_jax.core.utils import one_line, read_json_object


@dataclasses.dataclass(frozen=True)
class Args:
    run_dir: tyro.conf.Positional[Path]
    """A training run directory (the --out of scripts/train.py); one of several seeds: each seed."""
    out: Path | None = None
    """The .pt to write, the .pt2 and .json beside it (default: RUN_DIR/actor.pt; each seed's own)."""
    step: int | None = None
    """Checkpoint step to export (default: the latest)."""
    overwrite: bool = False
    """Replace an earlier export's actor.pt, actor.pt2 and actor.json."""


def existing_outputs(out: Path) -> list[Path]:
    """The files of an earlier export that writing ``out`` (``*.pt``) would replace: it, its .pt2 and .json."""
    if out.suffix != ".pt":
        return []  # the export refuses the name itself (ddpg_jax.deploy.export.check_output)
    return [p for p in (out, out.with_suffix(".pt2"), out.with_suffix(".json")) if p.is_file()]


def seed_run_dirs(run_dir: Path) -> list[Path]:
    """The seeds' run directories of a run that trained several at once (empty otherwise; read without JAX)."""
    try:
        runs = json.loads((Path(run_dir) / "config.json").read_text()).get("runs") or []
    except (OSError, ValueError, AttributeError):
        return []  # no or no readable run: export_run says so
    return [Path(run_dir) / r["dir"] for r in runs]


def input_problem(run_dir: Path) -> str | None:
    """What is wrong with ``run_dir`` as a run to export, read without JAX or torch (the folder and
    its config.json; the checkpoint is checked by ``export_run`` before anything is written), or None."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        return f"{run_dir} does not exist: pass a training run directory (the --out of scripts/train.py)"
    if not run_dir.is_dir():
        return f"{run_dir} is not a folder: pass a training run directory (the --out of scripts/train.py)"
    if not (run_dir / "config.json").is_file():
        return f"{run_dir} is not a training run directory: no config.json (pass the --out of scripts/train.py)"
    try:
        read_json_object(run_dir / "config.json")
    except ValueError as err:
        return f"{err}; restore it from a copy, or train the run again"
    return None


def summary_lines(run_dir: Path, meta: dict, result) -> list[str]:
    """What an export printed: the run and checkpoint, the network, the parity check's measured
    difference, the training range, and the three files (each line within 80 columns but a long path)."""
    check = meta.get("export_check") or {}
    rng = meta.get("training_range") or {}
    sizes = [meta["observation"]["size"], *meta["network"]["hidden"], meta["action"]["size"]]
    lines = [
        f"exported {run_dir}: run {meta['run']['run_id']}, checkpoint {meta['run']['checkpoint_step']}",
        f"  actor: {' -> '.join(map(str, sizes))} (Linear layers, ReLU between, tanh out)",
        f"  torch and JAX agree: max |difference| {result.max_abs_diff:.1e} over {check.get('inputs', 'the check')} states",
        "  (within float32 rounding); weights bit-exact",
    ]
    if rng:
        lines.append(f"  trained on {rng['text']} (in the metadata)")
    lines += [
        f"  TorchScript (torch.jit.load): {result.paths.torchscript}",
        f"  torch.export (torch.export.load(...).module()): {result.paths.program}",
        f"  metadata: {result.paths.sidecar}",
    ]
    return lines


def main(args: Args) -> int:
    problem = input_problem(args.run_dir)  # the input first, then the outputs
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    seeds = seed_run_dirs(args.run_dir)
    if seeds and args.out is not None:
        print(
            f"error: --out {args.out}: {args.run_dir} holds {len(seeds)} seeds, each exported into its own folder; "
            f"drop --out, or export one seed: python scripts/export.py {seeds[0]} --out {args.out}",
            file=sys.stderr,
        )
        return 2
    jobs = [(d, d / "actor.pt") for d in seeds] or [(args.run_dir, args.out if args.out is not None else args.run_dir / "actor.pt")]
    for _, out in jobs:
        existing = existing_outputs(out)
        if existing and not args.overwrite:  # before torch, JAX or the checkpoint are loaded
            names = ", ".join(p.name for p in existing)
            print(
                f"error: --out {out}: an earlier export is there ({names}); pass --overwrite to replace it, or choose another --out",
                file=sys.stderr,
            )
            return 2
    try:  # here, not at the top: torch (optional, the export extra) and JAX load only for an export to do
        from ddpg_jax.deploy import export as export_lib
    except ImportError as err:  # torch is an optional dependency
        if (err.name or "").split(".")[0] != "torch":
            print(
                f'error: ddpg_jax.export cannot be imported ({err}); reinstall ddpg_jax (pip install ".[export]" in a clone)',
                file=sys.stderr,
            )
            return 2
        print(f"error: the export needs PyTorch ({err}); install it with pip install \".[export]\" in a clone of ddpg_jax, "
              f"or pip install \"ddpg_jax[export]\" where the package is installed", file=sys.stderr)  # fmt: skip
        return 2
    from ddpg_jax.runs.checkpoint import CheckpointError  # with the export: JAX and orbax
    from ddpg_jax.runs.rundir import RunDirError

    for run_dir, out in jobs:
        try:
            result = export_lib.export_run(run_dir, out, step=args.step)  # the run and its checkpoint checked, then --out
        except (export_lib.ExportError, RunDirError, CheckpointError) as err:
            print(f"error: {one_line(err)}", file=sys.stderr)
            return 2
        except OSError as err:
            print(
                f"error: could not write the export ({one_line(err)}); existing files were left as they were; check --out and free space",
                file=sys.stderr,
            )
            return 2
        meta = result.metadata
        for line in summary_lines(run_dir, meta, result):
            print(line)
    return 0


def cli(argv: list[str] | None = None) -> int:
    """The command: parse the arguments, run, return the exit code."""
    args = helptext.parse(Args, argv, summary=__doc__ or "")
    try:
        return main(args)
    except KeyboardInterrupt:  # the files are written at the end, each whole (write_files)
        return exits.interrupted("no file is half-written (an export ends by moving its three files into place)")


if __name__ == "__main__":
    sys.exit(cli())
