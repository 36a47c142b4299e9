"""Write the actor of each stable-baselines3 checkpoint as a ``.npz`` beside it, for numpy-only inference.

    python -m agents.export_actors                       # every shipped checkpoint
    python -m agents.export_actors my_ppo.zip            # your own
    python -m agents.export_actors --check               # exit 1 if a shipped .npz is missing or stale

Needs the ``rl`` extra (it reads the ``.zip`` with stable-baselines3). The ``.npz``
(:meth:`agents.numpy_actor.NumpyActor.save`) holds the actor's float32 weights exactly as
:meth:`~agents.numpy_actor.NumpyActor.from_sb3` extracts them, whether the inverter ids are
appended (``agent_id``) and the SHA-256 of the ``.zip`` it came from; :func:`agents.load_policy`
runs it when torch is not installed and refuses it when the ``.zip`` has changed since.
``python -m agents.train`` writes it for every checkpoint it saves.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def export_actor(checkpoint: "str | Path") -> Path:
    """Write ``<checkpoint>.npz`` from the SB3 checkpoint ``checkpoint`` (a ``.zip``); returns its path."""
    from agents import actor_file, file_sha256
    from agents.checkpoint_check import load_checked, read_metadata
    from agents.sb3_policy import load_policy as sb3_load

    checkpoint = Path(checkpoint)
    meta = read_metadata(checkpoint)
    policy = load_checked(checkpoint, "numpy", sb3_load)  # UnsupportedActor when there is no numpy actor
    info = {"name": checkpoint.stem, "algo": meta["algo"], "agent_id": bool(meta.get("agent_id", True)),
            "source": checkpoint.name, "source_sha256": file_sha256(checkpoint)}
    if "obs_fields" in meta:  # absent in the checkpoints trained on the nine base fields (and so in their files)
        info["obs_fields"] = list(policy.obs_fields)
    return policy.actor.save(actor_file(checkpoint), info)


def shipped_checkpoints() -> list[Path]:
    from agents.shipped import SHIPPED, checkpoint_path

    return [checkpoint_path(name) for name in SHIPPED]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.export_actors", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="*", type=Path, help="SB3 .zip files (default: every shipped checkpoint)")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if an .npz differs from its export")
    args = parser.parse_args(argv)
    import tempfile

    from agents import actor_file

    stale = []
    for ckpt in args.checkpoints or shipped_checkpoints():
        if not args.check:
            print(export_actor(ckpt))
            continue
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp) / ckpt.name
            copy.write_bytes(ckpt.read_bytes())
            fresh = export_actor(copy).read_bytes()
        target = actor_file(ckpt)
        if not target.is_file() or target.read_bytes() != fresh:
            stale.append(str(target))
    if stale:
        print("missing or stale (python -m agents.export_actors rewrites them): " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
