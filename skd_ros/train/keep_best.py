"""The loop SKD's training and the student's distillation share: step, validate, keep the best.

Every ``val_every`` steps (and at the last one) the model is validated; it is kept
(``save_best``) when its validation matching score beats the best so far while it holds the
guard's floor and gains more on validation than it loses on the guard (``keeps``), and the run
is checkpointed, so a stopped run resumes from its last validation. With ``start_is_candidate``
the starting model is validated and kept before the first step: a fine-tune that never beats it
keeps it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import torch
from tqdm import tqdm

from skd_ros.train.checkpoint import restore_training, save_training


@dataclass(frozen=True)
class LoopLimits:
    """When the loop stops and how often it validates."""

    max_steps: int
    max_minutes: float  # counted from ``start`` (time.monotonic()), loading included
    start: float
    val_every: int
    guard_floor: float  # the least guard matching score a kept model may have

    @classmethod
    def of(cls, cfg: Any, start: float) -> LoopLimits:
        """Read the limits off a ``SkdTrainConfig`` or ``FastTrainConfig``."""
        return cls(cfg.max_steps, cfg.max_minutes, start, cfg.val_every, cfg.guard_floor)


def validation_scores(
    score: Callable[[list[dict]], float], val: list[dict], guard: list[dict]
) -> dict[str, float]:
    """``val_ms``: ``score`` of the validation pairs; ``guard_ms`` of the guard's, if any."""
    scores = {'val_ms': score(val)}
    if guard:
        scores['guard_ms'] = score(guard)
    return scores


def outweighs(val: float, val_start: float, guard: float, guard_start: float) -> bool:
    """Whether a model's relative validation gain over its start exceeds its relative guard loss.

    A fine-tune replaces the model it started from only on more evidence for the user's data
    than against it on the guard's: on a simulated VLP-16 walk a student gaining 1.3 % on
    validation while its guard fell 3.9 % lost 17.5 % on kitti00. A start scoring 0 is beaten.
    """
    if val_start <= 0 or guard_start <= 0:
        return True
    return val / val_start - 1 > 1 - guard / guard_start


def keeps(
    scores: dict[str, float],
    best: float,
    guard_floor: float,
    start: dict[str, float] | None = None,
) -> bool:
    """Whether a checkpoint beats ``best`` on validation and holds the guard's floor.

    With the ``start`` model's scores and a guard, its gain must also outweigh its guard loss.
    """
    if scores['val_ms'] <= best or scores.get('guard_ms', math.inf) < guard_floor:
        return False
    if start is None or 'guard_ms' not in scores or 'guard_ms' not in start:
        return True
    return outweighs(scores['val_ms'], start['val_ms'], scores['guard_ms'], start['guard_ms'])


def run_keep_best(
    limits: LoopLimits,
    modules: dict[str, torch.nn.Module],
    opt: torch.optim.Optimizer,
    generator: torch.Generator,
    train_step: Callable[[], float],
    validate: Callable[[], dict[str, float]],
    save_best: Callable[[int, dict[str, float]], None],
    best_path: Path,
    log: TextIO,
    *,
    resume: bool,
    start_is_candidate: bool,
    desc: str,
    postfix: dict[str, str] | None = None,
) -> None:
    """Run ``train_step`` (one optimiser step, returning its loss) until ``limits`` stop it.

    ``modules``, ``opt`` and ``generator`` are checkpointed to ``checkpoint.pt`` beside
    ``best_path`` (what ``save_best`` writes) at each validation; ``resume`` continues from it.
    If no model was kept (``best_path`` missing at the end), the last one is saved there.
    ``log`` gets one JSON line per step (loss, minutes, and the scores where validated).
    ``postfix``: fixed fields shown on the progress bar beside the latest ``val_ms``.
    """
    checkpoint_path = best_path.with_name('checkpoint.pt')
    step, best, extra = 0, -1.0, {}
    if resume and checkpoint_path.is_file():
        step, best, extra = restore_training(checkpoint_path, modules, opt, generator)
    start_scores = extra.get('start')
    if start_is_candidate and step == 0:
        start_scores = validate()
        best = start_scores['val_ms']
        save_best(0, start_scores)
        log.write(json.dumps({'step': 0, **start_scores}) + '\n')
    bar = tqdm(total=limits.max_steps, initial=step, desc=desc)
    while step < limits.max_steps and time.monotonic() - limits.start < 60 * limits.max_minutes:
        loss = train_step()
        step += 1
        bar.update()
        minutes = (time.monotonic() - limits.start) / 60
        record = {'step': step, 'loss': loss, 'minutes': minutes}
        if step % limits.val_every == 0 or step == limits.max_steps:
            scores = validate()
            record.update(scores)
            if keeps(scores, best, limits.guard_floor, start_scores):
                best = scores['val_ms']
                save_best(step, scores)
            save_training(checkpoint_path, modules, opt, generator, step, best,
                          {'start': start_scores} if start_scores else None)  # fmt: skip
            bar.set_postfix(val_ms=f'{scores["val_ms"]:.3f}', **(postfix or {}))
        log.write(json.dumps(record) + '\n')
        log.flush()
    bar.close()
    if not best_path.is_file():
        save_best(step, {'val_ms': best})
