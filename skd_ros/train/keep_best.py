"""The loop SKD's training and the student's distillation share: step, validate, keep the best.

Every ``val_every`` steps (and at the last one) the model is validated; it is kept
(``save_best``) when its validation matching score beats the best so far while it holds the
guard's floor (``keeps``), and the run is checkpointed, so a stopped run resumes from its last
validation. With ``start_is_candidate`` the starting model is validated and kept
before the first step: a fine-tune that never beats it keeps it.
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


def keeps(scores: dict[str, float], best: float, guard_floor: float) -> bool:
    """Whether a checkpoint beats ``best`` on validation and holds the guard's floor."""
    return scores['val_ms'] > best and scores.get('guard_ms', math.inf) >= guard_floor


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
    step, best = 0, -1.0
    if resume and checkpoint_path.is_file():
        step, best = restore_training(checkpoint_path, modules, opt, generator)
    if start_is_candidate and step == 0:
        scores = validate()
        best = scores['val_ms']
        save_best(0, scores)
        log.write(json.dumps({'step': 0, **scores}) + '\n')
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
            if keeps(scores, best, limits.guard_floor):
                best = scores['val_ms']
                save_best(step, scores)
            save_training(checkpoint_path, modules, opt, generator, step, best)
            bar.set_postfix(val_ms=f'{scores["val_ms"]:.3f}', **(postfix or {}))
        log.write(json.dumps(record) + '\n')
        log.flush()
    bar.close()
    if not best_path.is_file():
        save_best(step, {'val_ms': best})
