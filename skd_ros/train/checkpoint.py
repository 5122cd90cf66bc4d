"""Training checkpoints that load without running code from the file.

A checkpoint holds only tensors, numbers, strings, bools, None, lists, tuples and dicts (model
and optimizer state dicts, step counters, the torch RNG state as a uint8 tensor, numpy's
generator state as a dict of ints and strings), so `torch.load(weights_only=True)` reads it:
resuming from a file someone sent cannot unpickle an arbitrary object. A file that holds
anything else is refused with `CheckpointError`.
"""

from pathlib import Path
from typing import Any

import torch


class CheckpointError(ValueError):
    """A checkpoint file is missing, damaged, or holds more than plain data."""


def save_checkpoint(state: dict[str, Any], path: Path) -> None:
    """Write `state` to `path` atomically (a temporary file, then a rename)."""
    tmp = path.with_name(path.name + '.tmp')
    torch.save(state, tmp)
    tmp.replace(path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint written by `save_checkpoint` (plain data only) onto the CPU."""
    if not path.is_file():
        raise CheckpointError(f'{path}: checkpoint not found')
    try:
        state = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as exc:  # noqa: BLE001 (unpickling refused, truncated zip, not torch)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f'{path}: not a loadable checkpoint (only plain tensors, numbers, lists and dicts '
            f'are accepted): {first}'
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f'{path}: a checkpoint is a dict, this holds {type(state).__name__}')
    return state


def save_training(
    path: Path,
    modules: dict[str, torch.nn.Module],
    opt: torch.optim.Optimizer,
    generator: torch.Generator,
    step: int,
    best: float,
    extra: dict[str, Any] | None = None,
) -> None:
    """Checkpoint a training loop: its ``modules`` by name, optimizer, RNG, step and best score.

    ``extra``: plain data the loop needs back on resume (``restore_training`` returns it).
    """
    state = {name: module.state_dict() for name, module in modules.items()}
    state.update(opt=opt.state_dict(), step=step, best=best, generator=generator.get_state(),
                 extra=extra or {})  # fmt: skip
    save_checkpoint(state, path)


def restore_training(
    path: Path,
    modules: dict[str, torch.nn.Module],
    opt: torch.optim.Optimizer,
    generator: torch.Generator,
) -> tuple[int, float, dict[str, Any]]:
    """Load what ``save_training`` wrote into the loop's objects; return (step, best, extra)."""
    state = load_checkpoint(path)
    for name, module in modules.items():
        module.load_state_dict(state[name])
    opt.load_state_dict(state['opt'])
    generator.set_state(state['generator'])
    return state['step'], state['best'], state.get('extra', {})
