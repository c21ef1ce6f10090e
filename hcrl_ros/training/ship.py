"""`hcrl ship`: turn a training checkpoint into the file that goes in models/ — float16 weights (half the
size; loading casts them back to float32), no optimizer state, the training record kept, and the run
paths it names rewritten to the shipped ones."""
from __future__ import annotations

from pathlib import Path

from hcrl_ros.agents.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from hcrl_ros.agents.flat_controller import FlatController
from hcrl_ros.agents.meta_controller import MetaController
from hcrl_ros.agents.subtask_controller import SubtaskController

MODEL_CLASSES = {cls.checkpoint_kind: cls for cls in (SubtaskController, MetaController, FlatController)}
TRAINING_ONLY = ("optimizer", "optimizer_phase", "phase", "best_score", "select_split", "select_metric")


def ship_checkpoint(src, dst, subtask_checkpoint: str | None = None) -> Path:
    ckpt = load_checkpoint(src, None)
    if ckpt.kind not in MODEL_CLASSES:
        raise CheckpointError(f"{src}: cannot ship a {ckpt.kind!r} checkpoint (known: {', '.join(MODEL_CLASSES)})")
    model = load_model(src, MODEL_CLASSES[ckpt.kind]).half()
    extra = {k: v for k, v in ckpt.extra.items() if k not in TRAINING_ONLY}
    extra.update(shipped_from=str(src), weights="float16")
    if subtask_checkpoint is not None:
        extra["subtask_checkpoint"] = subtask_checkpoint
    return save_checkpoint(dst, model, ckpt.config, extra)


def main(args) -> int:
    path = ship_checkpoint(args.checkpoint, args.out, args.subtask_checkpoint)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return 0
